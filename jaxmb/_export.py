"""The ``export`` speed device: a kernel's traced and lowered program kept on disk beside JAX's
persistent compilation cache, so that a new process skips tracing and lowering it.

JAX's persistent cache keeps compiled programs, but finding one needs the program's lowered
text, so every new process still traces and lowers jaxmb's whole simulation (about 1 s of
Python for a small model). With this device on and the cache enabled
(:func:`jaxmb.enable_compilation_cache`), a kernel made with ``export=key_fn`` is exported
(``jax.export``) the first time, its serialized form written under the cache directory, and
always run through ``Exported.call``; a later process whose call has the same key reads it back
and compiles the same module, which JAX's cache then finds.

``key_fn(static, args)`` describes everything the program depends on beyond jaxmb's own code
(the traced programs of the user's functions, with their constants, and the static options),
or returns None where it cannot (the program is then traced as usual). The key adds jaxmb's
source, which jax and jaxlib are installed (their files' paths, sizes and times), the backend,
float64 mode, the compiler options and ``XLA_FLAGS``. Anything that fails here is logged and
the call goes the usual way.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import logging
import os
import pathlib
import threading

import jax
import jax.extend.core as jcore
import numpy as np

from . import _speed
from ._compile import abstract_key

__all__ = ["exported_call", "forget_loaded", "jaxpr_digest"]

logger = logging.getLogger("jaxmb")

_LOADED: dict = {}  # key -> jax.jit(Exported.call) of this process
_LOCK = threading.Lock()


def forget_loaded() -> None:
    """Let go of the exported programs this process has read or made (for clear_caches; the
    files stay)."""
    with _LOCK:
        _LOADED.clear()


@functools.cache
def _source_digest() -> str:
    """A digest of jaxmb's own source files: a program exported by other code never matches."""
    h = hashlib.sha256()
    root = pathlib.Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def jaxpr_digest(closed) -> str | None:
    """A digest of a ClosedJaxpr's text and of the values of its constants and of those of
    every nested jaxpr (a jit inside keeps its own, which the text names only), or None where
    it cannot stand for the function: a constant is a tracer (a function closing over a
    value of a user's trace), or a custom derivative rule is inside (the text names the rule,
    not what it computes)."""
    h = hashlib.sha256(str(closed.jaxpr).encode())
    return h.hexdigest() if _digest_into(h, closed.jaxpr, closed.consts) else None


def _digest_into(h, jaxpr, consts) -> bool:
    for c in consts:
        if isinstance(c, jax.core.Tracer):
            return False
        a = np.asarray(c)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    for eqn in jaxpr.eqns:
        if eqn.primitive.name.startswith("custom_"):
            return False
        for value in eqn.params.values():
            for v in value if isinstance(value, tuple | list) else (value,):
                if isinstance(v, jcore.ClosedJaxpr):
                    ok = _digest_into(h, v.jaxpr, v.consts)
                elif isinstance(v, jcore.Jaxpr):
                    ok = _digest_into(h, v, ())
                else:
                    continue
                if not ok:
                    return False
    return True


@functools.cache
def _can_serialize() -> bool:
    """Whether jax.export can serialize here: it needs the flatbuffers package (the extra
    ``jaxmb[cache]``); said once in the log where it is missing."""
    if importlib.util.find_spec("flatbuffers") is not None:
        return True
    logger.info("jaxmb: the export device is off: jax.export needs the flatbuffers package "
                "to keep programs (pip install 'jaxmb[cache]')")
    return False


@functools.cache
def _installed_jax() -> tuple:
    """Which jax and jaxlib this process runs: their package files' paths, sizes and
    modification times (another install, of any release, is another file)."""
    import jaxlib

    out = []
    for module in (jax, jaxlib):
        path = pathlib.Path(module.__file__)
        st = path.stat()
        out.append((str(path), st.st_size, st.st_mtime_ns))
    return tuple(out)


@functools.cache
def _prime_lapack():
    """jaxlib 0.8 sets up its LAPACK kernels for the CPU when it lowers a first linear algebra
    call; an exported program read from disk lowers none, and its LAPACK calls crashed the
    process (a segmentation fault). Lowering a 2x2 LU, without compiling it, sets them up."""
    if jax.default_backend() == "cpu":
        jax.jit(jax.scipy.linalg.lu_factor).lower(np.eye(2, dtype=np.float32))


def _directory() -> str | None:
    base = jax.config.jax_compilation_cache_dir
    return os.path.join(base, "jaxmb-export") if base else None


def exported_call(name, fun, static, named, options, key_fn):
    """A callable running ``fun(*named.values())`` (``fun`` closing over the ``static``
    arguments) through its exported program (see the module docstring), or None where the
    device does not apply (off, no compilation cache, no key, a program that does not
    export)."""
    if not _speed.enabled("export"):
        return None
    directory = _directory()
    if directory is None or not _can_serialize():
        return None
    try:
        described = key_fn(static, named)
    except Exception as err:  # noqa: BLE001 - the usual path stays open, and says why
        logger.info("jaxmb: %s not exported (its key failed: %s: %s)", name,
                    type(err).__name__, err)
        return None
    if described is None:
        return None
    args = tuple(named.values())
    text = repr((name, described, abstract_key(args), sorted(options.items()),
                 _source_digest(), _installed_jax(), jax.default_backend(), jax.device_count(),
                 bool(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision),
                 str(jax.config.jax_numpy_dtype_promotion), os.environ.get("XLA_FLAGS", "")))
    key = hashlib.sha256(text.encode()).hexdigest()
    with _LOCK:
        call = _LOADED.get(key)
    if call is None:
        call = _load_or_export(name, key, directory, fun, args, options)
        if call is None:
            return None
        with _LOCK:
            _LOADED[key] = call
    return functools.partial(call, *args)


def _load_or_export(name, key, directory, fun, args, options):
    path = os.path.join(directory, key + ".bin")
    exp = None
    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                exp = jax.export.deserialize(bytearray(f.read()))
        except Exception as err:  # noqa: BLE001 - a damaged file is exported again
            logger.warning("jaxmb: could not read the exported %s at %s (%s: %s); exporting "
                           "it again", name, path, type(err).__name__, err)
            exp = None
    if exp is not None:
        _prime_lapack()
    else:
        try:
            exp = jax.export.export(jax.jit(fun))(*args)
            data = exp.serialize()
        except Exception as err:  # noqa: BLE001 - not every program exports (callbacks)
            logger.info("jaxmb: %s runs without the export device (%s: %s)", name,
                        type(err).__name__, str(err).splitlines()[0] if str(err) else "")
            return None
        try:
            os.makedirs(directory, exist_ok=True)
            tmp = f"{path}.{os.getpid()}-{threading.get_ident()}.tmp"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError as err:
            logger.warning("jaxmb: could not write the exported %s to %s (%s)", name, path, err)
    return jax.jit(exp.call, compiler_options=options or None)
