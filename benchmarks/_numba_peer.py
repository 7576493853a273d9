"""A compiled Newton peer for benchmarks/newton.py: the code an expert writes when speed is all
that matters and generality is not.

One numba function per problem runs a Newton loop on each guess, in parallel over the cores
(numba.prange directly over the guesses); each guess stops as soon as it converges, so a
finished guess costs nothing more. The residual is the same equations, in the same row order,
as the NumPy functions in _problems.py, and the Newton step J dq = C is solved by hand, the way
the structure of the hand-derived Jacobian allows: no general LU, no LAPACK, no array
operation, and no heap allocation inside the iteration loop.

  seed_task4    q = [r, phi], C = [c^2 + h^2 - r^2, c tan(phi) - h]: J is diagonal,
                diag(-2 r, c / cos^2(phi)), with c / cos^2(phi) computed as c (1 + tan^2(phi))
                from the tan already at hand, so the step is two scalar divisions.
  slider_crank  9 coordinates (x, y, theta of crank, rod and slider): J is block triangular.
                The drivers give dtheta1, dtheta3 and dy3, the ground pin dx1 and dy1; the sum
                of the two y-rows of the revolutes gives dtheta2 (the 2x2 block in dy2, dtheta2,
                [[-1, a], [1, a]] with a = cos(theta2) l2 / 2, eliminated with the pivots -1 and
                2 a), then dy2 and, from the x-rows, dx2 and dx3. All scalars.
  chain10       closed loop of N links (N from the params' lengths, any N >= 3): the drivers
                give dtheta_0..dtheta_{N-3}; a forward sweep along the chain through the ground
                pin of link 0 and the N - 1 revolutes gives every dx_i, dy_i as a known part
                plus multiples of u = dtheta_{N-2} and w = dtheta_{N-1}; the end pin's two rows
                then give a 2x2 system for (u, w), solved with partial pivoting, and the last
                two links are back-substituted. O(N) per iteration; the step is kept in one
                array of 3 N entries allocated per guess, outside the iteration loop.

The stopping rule is that of newton.py: at most MAX_ITER Newton updates; before each update C
is evaluated, and the guess has converged when max|C| <= TOL. A guess whose C or J has a
non-finite entry stops unconverged, and so does one whose step is singular: a pivot counts as
singular when |pivot| <= n * eps * (largest |entry| of its row), which covers an exactly zero
pivot. For task 4 each row's only entry is its pivot, so that is an exactly zero pivot (r = 0).
For the slider-crank and the chain the pivots tested are those of the 2x2 blocks (row scales
taken in the reduced 2x2 rows); the other pivots are +-1 in rows whose other entries are at most
l / 2 in size, so they could count as singular only for links as long as 2 / (n eps) (over
1e14) and are not tested. In those two problems J's entries are +-1 and l/2 times the sine or
cosine of an angle that also enters C, so a finite C implies a finite J and only C is checked.
iters counts the updates taken. Compiled with fastmath=False (plain IEEE float64) and
error_model="numpy" (no division checks; every division is guarded by the singularity test).

Usage:
    run = make("chain10", jaxmb.models.closed_chain(10).params)
    q, ok = run(q0s)              # q0s: (B, n) float64
    q, ok, iters = solve("seed_task4", None, q0s)

numba is imported on first use, so importing this module works without it.
"""

from __future__ import annotations

import functools

import numpy as np

KEYS = ("seed_task4", "slider_crank", "chain10")
TOL = 1e-10
MAX_ITER = 50
EPS = float(np.finfo(np.float64).eps)


def available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _params(key, params):
    """The problem's parameters as the tuple of arguments its compiled driver takes after
    (q0s, t, tol, max_iter), and the number of coordinates."""
    if key == "seed_task4":
        p = params or {"c": 3.0, "h": 4.0}
        return (float(p["c"]), float(p["h"])), 2
    if key == "slider_crank":
        p = params or {"crank": 0.2, "rod": 0.5, "omega": 2.0}
        return (float(p["crank"]), float(p["rod"]), float(p["omega"])), 9
    if key == "chain10":
        if params is None:
            raise ValueError("chain10 needs the model's params (lengths, ground, theta0, omega)")

        def arr(name):
            return np.ascontiguousarray(params[name], dtype=np.float64).reshape(-1)

        lengths, theta0, omega = arr("lengths"), arr("theta0"), arr("omega")
        N = lengths.shape[0]
        if N < 3 or theta0.shape[0] < N - 2 or omega.shape[0] < N - 2:
            raise ValueError(f"chain10 needs >= 3 lengths and N - 2 driver angles and rates, "
                             f"got {N}, {theta0.shape[0]}, {omega.shape[0]}")
        return (lengths, float(params["ground"]), theta0, omega), 3 * N
    raise KeyError(f"unknown problem {key!r}; one of {KEYS}")


@functools.cache
def _drivers():
    """The numba drivers, one per problem key (each compiles on its first call)."""
    import numba

    jit = functools.partial(numba.njit, parallel=True, fastmath=False, error_model="numpy",
                            cache=False)
    eps = EPS

    @jit
    def task4(q0s, t, tol, max_iter, c, h):
        B = q0s.shape[0]
        q = np.empty((B, 2))
        ok = np.zeros(B, np.bool_)
        iters = np.zeros(B, np.int32)
        k0 = c * c + h * h
        for b in numba.prange(B):
            r = q0s[b, 0]
            phi = q0s[b, 1]
            conv = False
            k = 0
            for _ in range(max_iter + 1):  # ends by a break: at the latest k == max_iter
                C0 = k0 - r * r
                tn = np.tan(phi)
                C1 = c * tn - h
                d0 = -2.0 * r
                d1 = c * (1.0 + tn * tn)  # c / cos^2(phi), without a second transcendental
                if C0 * 0.0 + C1 * 0.0 + d0 * 0.0 + d1 * 0.0 != 0.0:  # a non-finite entry
                    break
                if max(abs(C0), abs(C1)) <= tol:
                    conv = True
                    break
                # a row whose only entry is its pivot p is singular iff |p| <= 2 eps |p|: p == 0
                if k == max_iter or d0 == 0.0 or d1 == 0.0:
                    break
                r -= C0 / d0
                phi -= C1 / d1
                k += 1
            q[b, 0] = r
            q[b, 1] = phi
            ok[b] = conv
            iters[b] = k
        return q, ok, iters

    @jit
    def slider_crank(q0s, t, tol, max_iter, l1, l2, omega):
        B = q0s.shape[0]
        q = np.empty((B, 9))
        ok = np.zeros(B, np.bool_)
        iters = np.zeros(B, np.int32)
        hl1 = 0.5 * l1
        hl2 = 0.5 * l2
        tiny = 9 * eps
        wt = omega * t
        for b in numba.prange(B):
            x1 = q0s[b, 0]
            y1 = q0s[b, 1]
            th1 = q0s[b, 2]
            x2 = q0s[b, 3]
            y2 = q0s[b, 4]
            th2 = q0s[b, 5]
            x3 = q0s[b, 6]
            y3 = q0s[b, 7]
            th3 = q0s[b, 8]
            conv = False
            k = 0
            for _ in range(max_iter + 1):  # ends by a break: at the latest k == max_iter
                s1 = np.sin(th1)
                c1 = np.cos(th1)
                s2 = np.sin(th2)
                c2 = np.cos(th2)
                C0 = x1 - c1 * hl1                      # ground pin of the crank
                C1 = y1 - s1 * hl1
                C2 = (x1 + c1 * hl1) - (x2 - c2 * hl2)  # crank - rod
                C3 = (y1 + s1 * hl1) - (y2 - s2 * hl2)
                C4 = (x2 + c2 * hl2) - x3               # rod - slider
                C5 = (y2 + s2 * hl2) - y3
                C6 = y3                                 # slider on the x axis
                C7 = th3                                # slider does not turn
                C8 = th1 - wt                           # crank driver
                z = (C0 * 0.0 + C1 * 0.0 + C2 * 0.0 + C3 * 0.0 + C4 * 0.0 + C5 * 0.0
                     + C6 * 0.0 + C7 * 0.0 + C8 * 0.0)
                if z != 0.0:  # a non-finite entry
                    break
                rn = max(abs(C0), abs(C1), abs(C2), abs(C3), abs(C4), abs(C5), abs(C6),
                         abs(C7), abs(C8))
                if rn <= tol:
                    conv = True
                    break
                a = c2 * hl2   # d(rows 3 and 5)/d theta2
                p2 = a + a     # second pivot of [[-1, a], [1, a]]
                if k == max_iter or abs(p2) <= tiny * max(1.0, abs(a)):
                    break
                hx1 = -s1 * hl1
                hy1 = c1 * hl1
                hx2 = -s2 * hl2
                dth1 = C8
                dth3 = C7
                dy3 = C6
                dx1 = C0 + hx1 * dth1
                dy1 = C1 + hy1 * dth1
                r3 = C3 - dy1 - hy1 * dth1   # -dy2 + a dth2 = r3
                r5 = C5 + dy3                #  dy2 + a dth2 = r5
                dth2 = (r5 + r3) / p2
                dy2 = a * dth2 - r3
                dx2 = dx1 + hx1 * dth1 + hx2 * dth2 - C2
                dx3 = dx2 + hx2 * dth2 - C4
                x1 -= dx1
                y1 -= dy1
                th1 -= dth1
                x2 -= dx2
                y2 -= dy2
                th2 -= dth2
                x3 -= dx3
                y3 -= dy3
                th3 -= dth3
                k += 1
            q[b, 0] = x1
            q[b, 1] = y1
            q[b, 2] = th1
            q[b, 3] = x2
            q[b, 4] = y2
            q[b, 5] = th2
            q[b, 6] = x3
            q[b, 7] = y3
            q[b, 8] = th3
            ok[b] = conv
            iters[b] = k
        return q, ok, iters

    @jit
    def chain(q0s, t, tol, max_iter, lengths, ground, theta0, omega):
        B, n = q0s.shape
        N = lengths.shape[0]
        m = N - 2  # the first link that is not driven; the last is m + 1
        q = q0s.copy()
        ok = np.zeros(B, np.bool_)
        iters = np.zeros(B, np.int32)
        tiny = n * eps
        for b in numba.prange(B):
            qb = q[b]
            d = np.empty(n)  # the step of links 0..N-3 (the last two are kept in scalars)
            conv = False
            k = 0
            for _ in range(max_iter + 1):  # ends by a break: at the latest k == max_iter
                # link 0: ground pin at its base and its driver
                th = qb[2]
                s = np.sin(th)
                c = np.cos(th)
                hl = 0.5 * lengths[0]
                cx = qb[0] - c * hl
                cy = qb[1] - s * hl
                dth = (th - theta0[0]) - omega[0] * t
                z = cx * 0.0 + cy * 0.0 + dth * 0.0
                rn = max(abs(cx), abs(cy), abs(dth))
                hx = -s * hl  # d(tip)/d theta = -d(base)/d theta
                hy = c * hl
                dx = cx + hx * dth
                dy = cy + hy * dth
                d[0] = dx
                d[1] = dy
                d[2] = dth
                tipx = qb[0] + c * hl
                tipy = qb[1] + s * hl
                # links 1..N-3: revolute to the previous link and the driver, all known
                for j in range(1, m):
                    th = qb[3 * j + 2]
                    s = np.sin(th)
                    c = np.cos(th)
                    hl = 0.5 * lengths[j]
                    cx = tipx - (qb[3 * j] - c * hl)
                    cy = tipy - (qb[3 * j + 1] - s * hl)
                    dthj = (th - theta0[j]) - omega[j] * t
                    z += cx * 0.0 + cy * 0.0 + dthj * 0.0
                    rn = max(rn, abs(cx), abs(cy), abs(dthj))
                    hxj = -s * hl
                    hyj = c * hl
                    dx = dx + hx * dth + hxj * dthj - cx
                    dy = dy + hy * dth + hyj * dthj - cy
                    dth = dthj
                    hx = hxj
                    hy = hyj
                    d[3 * j] = dx
                    d[3 * j + 1] = dy
                    d[3 * j + 2] = dth
                    tipx = qb[3 * j] + c * hl
                    tipy = qb[3 * j + 1] + s * hl
                # link m: dtheta = u, dx_m = Xm + hxm u, dy_m = Ym + hym u
                th = qb[3 * m + 2]
                s = np.sin(th)
                c = np.cos(th)
                hl = 0.5 * lengths[m]
                cx = tipx - (qb[3 * m] - c * hl)
                cy = tipy - (qb[3 * m + 1] - s * hl)
                z += cx * 0.0 + cy * 0.0
                rn = max(rn, abs(cx), abs(cy))
                Xm = dx + hx * dth - cx
                Ym = dy + hy * dth - cy
                hxm = -s * hl
                hym = c * hl
                tipx = qb[3 * m] + c * hl
                tipy = qb[3 * m + 1] + s * hl
                # link m + 1: dtheta = w, dx_e = Xe + 2 hxm u + hxe w (and y)
                e = m + 1
                th = qb[3 * e + 2]
                s = np.sin(th)
                c = np.cos(th)
                hl = 0.5 * lengths[e]
                cx = tipx - (qb[3 * e] - c * hl)
                cy = tipy - (qb[3 * e + 1] - s * hl)
                Xe = Xm - cx
                Ye = Ym - cy
                hxe = -s * hl
                hye = c * hl
                # the end pin at (ground, 0): dx_e + hxe w = ex, dy_e + hye w = ey
                ex = (qb[3 * e] + c * hl) - ground
                ey = qb[3 * e + 1] + s * hl
                z += cx * 0.0 + cy * 0.0 + ex * 0.0 + ey * 0.0
                if z != 0.0:  # a non-finite entry
                    break
                rn = max(rn, abs(cx), abs(cy), abs(ex), abs(ey))
                if rn <= tol:
                    conv = True
                    break
                if k == max_iter:
                    break
                # [[m00, m01], [m10, m11]] [u, w] = [r0, r1], partial pivoting
                m00 = 2.0 * hxm
                m01 = 2.0 * hxe
                r0 = ex - Xe
                m10 = 2.0 * hym
                m11 = 2.0 * hye
                r1 = ey - Ye
                if abs(m10) > abs(m00):
                    m00, m01, r0, m10, m11, r1 = m10, m11, r1, m00, m01, r0
                if abs(m00) <= tiny * max(abs(m00), abs(m01)):
                    break
                f = m10 / m00
                p2 = m11 - f * m01
                if abs(p2) <= tiny * max(abs(m10), abs(m11)):
                    break
                w = (r1 - f * r0) / p2
                u = (r0 - m01 * w) / m00
                # the update: links 0..N-3 from d, the last two from u and w
                for i in range(3 * m):
                    qb[i] -= d[i]
                dxm = Xm + hxm * u
                dym = Ym + hym * u
                qb[3 * m] -= dxm
                qb[3 * m + 1] -= dym
                qb[3 * m + 2] -= u
                qb[3 * e] -= dxm + hxm * u + hxe * w - cx
                qb[3 * e + 1] -= dym + hym * u + hye * w - cy
                qb[3 * e + 2] -= w
                k += 1
            ok[b] = conv
            iters[b] = k
        return q, ok, iters

    return {"seed_task4": task4, "slider_crank": slider_crank, "chain10": chain}


def _batch(q0s, n):
    q0s = np.ascontiguousarray(q0s, dtype=np.float64)
    if q0s.ndim != 2 or q0s.shape[1] != n:
        raise ValueError(f"guesses must have shape (B, {n}), got {q0s.shape}")
    return q0s


def solve(key, params, q0s, t=0.0, tol=TOL, max_iter=MAX_ITER):
    """Newton on every guess of q0s (B, n): returns q (B, n), converged (B,) bool and the
    number of Newton updates (B,) int32."""
    p, n = _params(key, params)
    return _drivers()[key](_batch(q0s, n), float(t), float(tol), int(max_iter), *p)


def make(key, params=None):
    """The compiled peer for one problem: run(q0s, t=0.0) -> (q, converged). params is the
    model's params dict (needed for chain10; task 4 and slider-crank default to the benchmark's
    values). Compiles on the first call."""
    p, n = _params(key, params)
    drive = _drivers()[key]

    def run(q0s, t=0.0):
        q, ok, _ = drive(_batch(q0s, n), float(t), TOL, MAX_ITER, *p)
        return q, ok

    return run
