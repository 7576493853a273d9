"""One Newton step for a chunk of guesses: jaxmb's banded LU against its dense LU.

Both take the same Jacobians (C_q of ``jaxmb.models.closed_chain`` at noisy guesses, float64)
and the same row norms, and return the same steps to rounding; the dense one is LAPACK's getrf
of the augmented matrix and a back substitution, vmapped over the chunk (what ``solve_batch``
does with ``linear_solver="lu"``), the banded one ``jaxmb._linalg.band_newton_steps`` on the
band read out of the same J (in ``solve_batch`` the band comes from w + 1 jvps instead, which
this leaves out: it times the linear algebra only). Each
timing is the best of --repeats calls with block_until_ready, after a first call that compiles.

  python benchmarks/band.py                       # loops of 10 and 30 links, chunks 64 .. 4096
  python benchmarks/band.py --links 30 --chunks 64 512
"""

from __future__ import annotations

import argparse
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--links", type=int, nargs="+", default=[10, 30])
    ap.add_argument("--chunks", type=int, nargs="+", default=[64, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxmb
    from jaxmb import _linalg
    from jaxmb._compile import kernel_jit

    def best(fn, *a):
        jax.block_until_ready(fn(*a))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times.append(time.perf_counter() - t0)
        return min(times)

    print(f"Device: {jax.devices()[0].device_kind}; float64; us per matrix (best of "
          f"{args.repeats}).\n")
    print("| loop | n | kl, ku | chunk | dense LU | banded LU | dense / banded |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for links in args.links:
        model = jaxmb.models.closed_chain(links)
        n = model.q0.size

        def f(q, model=model):
            return model.constraints(q, 0.0, model.params)

        jac = jax.jit(jax.vmap(jax.jacfwd(f)))
        band = _linalg.band_structure(np.asarray(jac(jnp.asarray(model.q0)[None] + 0.01))[0]
                                      != 0)
        dense = kernel_jit()(jax.vmap(
            lambda J, r, m, ok: _linalg.newton_step(J, r, "lu", m, ok)))
        banded = kernel_jit()(lambda J, r, m, ok, band=band: _linalg.band_newton_steps(
            _linalg.band_rows(J, band), r, band, None, ok))
        for B in args.chunks:
            rng = np.random.default_rng(0)
            q = jnp.asarray(model.q0 + 0.1 * rng.standard_normal((B, n)))
            J, r = jac(q), jax.vmap(f)(q)
            row_max = jnp.max(jnp.abs(J), axis=2)
            ok = jnp.ones((B,), bool)
            a, b = dense(J, r, row_max, ok), banded(J, r, row_max, ok)
            diff = float(jnp.max(jnp.abs(a[0] - b[0])) / jnp.max(jnp.abs(a[0])))
            assert diff < 1e-10 and bool(jnp.all(a[1] == b[1])), diff
            td, tb = best(dense, J, r, row_max, ok), best(banded, J, r, row_max, ok)
            print(f"| {links} links | {n} | {band.kl}, {band.ku} | {B} | {td / B * 1e6:.2f} | "
                  f"{tb / B * 1e6:.2f} | {td / tb:.1f}x |")


if __name__ == "__main__":
    main()
