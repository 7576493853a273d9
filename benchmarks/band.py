"""A chunk's Jacobians and Newton steps: jaxmb's banded mode against its dense one.

C_q: ``jacfwd`` with the row norms and finiteness test that a dense pass takes (what
``solve_batch`` does with ``linear_solver="lu"``), against the w + 1 jvps of banded mode
with the same norms and its band check (``jaxmb.newton._band_jacobians``), at the same noisy
guesses of ``jaxmb.models.closed_chain`` (float64).

Step: from the same Jacobians, LAPACK's getrf of the augmented matrix and a back
substitution, vmapped over the chunk, against ``jaxmb._linalg.band_newton_steps`` on the band
rows read out of the same J; both return the same steps to rounding (checked). Each timing is
the best of --repeats calls with block_until_ready, after a first call that compiles.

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
    from jaxmb.newton import _band_jacobians, _jacobian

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
    print("| loop | n | kl, ku | chunk | C_q: jacfwd | C_q: w + 1 jvps | ratio | step: dense LU "
          "| step: banded LU | ratio |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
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
        dense_jac = kernel_jit()(jax.vmap(lambda q, f=f: _jacobian(f, q)))
        band_jac = kernel_jit()(lambda q, band=band, f=f: _band_jacobians(f, band, q))
        for B in args.chunks:
            rng = np.random.default_rng(0)
            q = jnp.asarray(model.q0 + 0.1 * rng.standard_normal((B, n)))
            J, r = jac(q), jax.vmap(f)(q)
            row_max = jnp.max(jnp.abs(J), axis=2)
            ok = jnp.ones((B,), bool)
            a, b = dense(J, r, row_max, ok), banded(J, r, row_max, ok)
            diff = float(jnp.max(jnp.abs(a[0] - b[0])) / jnp.max(jnp.abs(a[0])))
            assert diff < 1e-10 and bool(jnp.all(a[1] == b[1])), diff
            assert bool(jnp.all(band_jac(q)[4]))  # every lane passes the band check
            jd, jb = best(dense_jac, q), best(band_jac, q)
            td, tb = best(dense, J, r, row_max, ok), best(banded, J, r, row_max, ok)
            print(f"| {links} links | {n} | {band.kl}, {band.ku} | {B} | {jd / B * 1e6:.2f} | "
                  f"{jb / B * 1e6:.2f} | {jd / jb:.1f}x | {td / B * 1e6:.2f} | "
                  f"{tb / B * 1e6:.2f} | {td / tb:.1f}x |")


if __name__ == "__main__":
    main()
