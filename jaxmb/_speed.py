"""jaxmb's speed devices, and the switch that turns them off.

A speed device is code that exists only to make jaxmb faster; it never changes a result.
docs/performance.md describes each, with the benchmark that shows what it pays
(``python benchmarks/devices.py``):

- ``buffering``: C's transcendental functions of scalars, and a Newton lane's decision,
  evaluated once per pass in a conditional, where XLA would otherwise recompute them in every
  fusion that reads them (``jaxmb/newton/_program.py``);
- ``threads``: on a CPU, the chunks of a batch run on several host threads at once;
- ``queue``: over several devices, lanes that refill themselves from a queue of guesses;
- ``xla_options``: XLA compiler options measured to pay (where the compiler takes them);
- ``export``: with the compilation cache on, a simulation's traced program kept on disk, so
  a new process skips tracing and lowering it (``jaxmb/_export.py``);
- ``replay``: while a simulation's program is traced, C's jaxpr (traced once) replayed for
  every evaluation under jvp and vmap (``Constraints._replayed``).

The environment variable ``JAXMB_DISABLE`` turns devices off: a comma-separated list of these
names, or ``all``. It is read at every call, so it can be switched in a running process; the
compiled programs of both settings are kept apart.
"""

from __future__ import annotations

import os

__all__ = ["DEVICES", "enabled"]

DEVICES = ("buffering", "threads", "queue", "xla_options", "export", "replay")
_ENV = "JAXMB_DISABLE"


def disabled() -> frozenset:
    """The devices ``JAXMB_DISABLE`` turns off; a name it does not know is an error."""
    text = os.environ.get(_ENV, "").strip()
    if not text:
        return frozenset()
    names = {n.strip() for n in text.split(",") if n.strip()}
    if "all" in names:
        return frozenset(DEVICES)
    unknown = names - set(DEVICES)
    if unknown:
        raise ValueError(f"{_ENV}={text!r} names unknown speed devices {sorted(unknown)}; "
                         f"the devices are {list(DEVICES)} (or 'all')")
    return frozenset(names)


def enabled(name: str) -> bool:
    """Whether the speed device ``name`` is on (not named by ``JAXMB_DISABLE``)."""
    return name not in disabled()
