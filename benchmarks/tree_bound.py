"""How far the light tree's selection pmf falls below a light's share of the unoccluded contribution.

For shading points x (normal n) near emitters and every light l, the oracle contribution is

    c(l) = L̄_l ∫_l cos⁺θ_x cos θ_y / r² dA = L̄_l ∫_{Ω_l} cos⁺θ_x dω      (BSDF factor 1, no occlusion)

computed exactly in float64 (the triangle clipped to x's upper hemisphere, then Lambert's polygon
formula; disks as 64-gons), and p(l) = the tree's own `pmf`. R(l) = p(l) Σ_k c(k) / c(l) is 1 for
perfect importance sampling; a sample of l weighs 1/R(l) times the mean. Printed per scene and
receiver model: the min, 0.1% quantile and median over points of min_l R(l) (lights with
c(l) > 1e-12 Σc), the min over "lit" points (Σc ≥ 1e-3 × the median Σc: not the points in the plane
of a panel that no light reaches but at grazing angles), uniform selection's min R (1/N when one
light dominates), and how many (point, light) pairs with c > 0 had pmf 0.

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false python benchmarks/tree_bound.py [--points 600]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

SCENES = ["cornell-box:lights=1494", "lit-plane:lights=1000", "../shared/scenes/staircase2/pbrt-v4/scene-v4.pbrt",
          "../shared/scenes/corpus/coffee/pbrt-v4/scene-v4.pbrt",
          "../shared/scenes/corpus/veach-bidir/pbrt-v4/scene-v4.pbrt"]


# ---------------------------------------------------------------- oracle (numpy, float64)

def polygon_cosine_integral(x, n, V):
    """∫ cos⁺θ_x dω over each convex planar polygon V (..., k, 3) seen from x (3,) with unit normal n:
    the polygon clipped to n·(y − x) ≥ 0, then Lambert's formula ½ |Σ_edges Θ_e n·γ_e|."""
    U = np.asarray(V, np.float64) - x
    s = U @ n                                                     # (..., k) heights above x's plane
    k = U.shape[-2]
    out, keep = [], []
    for i in range(k):                                            # Sutherland-Hodgman, one plane
        a, b, sa, sb = U[..., i, :], U[..., (i + 1) % k, :], s[..., i], s[..., (i + 1) % k]
        out.append(a)
        keep.append(sa >= 0)
        t = sa / np.where(sa != sb, sa - sb, 1.0)
        out.append(a + t[..., None] * (b - a))
        keep.append((sa >= 0) != (sb >= 0))
    P = np.stack(out, -2)
    M = np.stack(keep, -1)
    order = np.argsort(~M, axis=-1, kind="stable")               # kept vertices first, in order
    P = np.take_along_axis(P, order[..., None], -2)
    M = np.take_along_axis(M, order, -1)
    cnt = M.sum(-1)
    idx = np.arange(P.shape[-2])
    last = np.maximum(cnt - 1, 0)
    P = np.where(M[..., None], P, np.take_along_axis(P, last[..., None, None], -2))   # pad: repeat last
    Q = np.where((idx == last[..., None])[..., None], P[..., :1, :],
                 np.where((idx < last[..., None])[..., None], np.roll(P, -1, axis=-2), P))
    cr = np.cross(P, Q)
    cn = np.linalg.norm(cr, axis=-1)
    theta = np.arctan2(cn, np.einsum("...i,...i->...", P, Q))
    e = np.where(cn > 0, theta * (cr @ n) / np.where(cn > 0, cn, 1.0), 0.0).sum(-1)
    return np.where(cnt >= 3, 0.5 * np.abs(e), 0.0)


def light_polygons(lights, disk_sides=64):
    """Each light as convex polygons (M, 3, 3) triangles plus owner (M,); disks as fans."""
    kind = np.asarray(lights.kind)
    p = np.asarray(lights.p, np.float64)
    tri = [p[kind == 0]]
    own = [np.flatnonzero(kind == 0)]
    for j in np.flatnonzero(kind == 2):
        c, nrm, r = p[j, 0], p[j, 1] / np.linalg.norm(p[j, 1]), float(np.asarray(lights.radius)[j])
        t = np.cross(nrm, [1.0, 0, 0] if abs(nrm[0]) < 0.9 else [0, 1.0, 0])
        t /= np.linalg.norm(t)
        b = np.cross(nrm, t)
        a = np.linspace(0, 2 * np.pi, disk_sides + 1)
        ring = c + r * (np.cos(a)[:, None] * t + np.sin(a)[:, None] * b)
        tri.append(np.stack([np.repeat(c[None], disk_sides, 0), ring[:-1], ring[1:]], 1))
        own.append(np.full(disk_sides, j))
    if np.any(kind == 1):
        raise NotImplementedError("sphere lights: no exact oracle here")
    return np.concatenate(tri), np.concatenate(own)


def contributions(lights, X, Nx, two_sided_receiver=False):
    """c (m, N) for points X (m, 3) with unit normals Nx (m, 3); the receiver one-sided (cos⁺θ_x, an
    opaque surface whose normal faces the viewer) or two-sided (|cos θ_x|, as the importance assumes)."""
    tri, own = light_polygons(lights)
    Lbar = np.asarray(lights.L, np.float64).mean(1)
    ax = np.asarray(lights.axis, np.float64)
    two = np.asarray(lights.two_sided)
    N = len(Lbar)
    C = np.zeros((len(X), N))
    for i, (x, n) in enumerate(zip(X, Nx)):
        e = polygon_cosine_integral(x, n, tri)
        if two_sided_receiver:
            e = e + polygon_cosine_integral(x, -n, tri)
        front = np.einsum("ij,ij->i", x - tri[:, 0], ax[own])
        e = np.where((front > 0) | two[own], e, 0.0)
        C[i] = np.bincount(own, weights=e, minlength=N) * Lbar
    return C


# ---------------------------------------------------------------- shading points near emitters

def near_points(scene, m, seed=0):
    """m points (X, N, tag) around the emitters: in front of / touching a panel (h from 1e-4 to 10
    emitter sizes, facing, edge-on and random normals), beside it in and near its plane, and on the
    scene's own surfaces near the emitters."""
    rng = np.random.default_rng(seed)
    lights = scene.lights
    tri, own = light_polygons(lights)
    ax = np.asarray(lights.axis, np.float64)[own]
    s = np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1))
    X, Nn, tag = [], [], []

    def tangent(a):
        t = np.cross(a, rng.normal(size=3))
        return t / np.linalg.norm(t)

    def rand_normal(a):
        v = rng.normal(size=3)
        return v / np.linalg.norm(v)

    V = np.asarray(scene.vertices, np.float64)
    light_of = np.asarray(scene.light_of)[:len(V)]
    surf = np.flatnonzero(light_of < 0)
    if len(surf):
        cen = V[surf].mean(1)
        lc = tri.mean(1)
        # distance of each surface triangle's centroid to the nearest emitter centroid (subsampled)
        sub = lc[rng.choice(len(lc), min(len(lc), 512), replace=False)]
        dmin = np.sqrt(((cen[:, None, :] - sub[None]) ** 2).sum(-1).min(1))
        near = surf[np.argsort(dmin)[:max(64, len(surf) // 50)]]
    else:
        near = surf
    for _ in range(m):
        j = rng.integers(len(tri))
        a = ax[j]
        b = rng.dirichlet([1, 1, 1]) if rng.random() < 0.5 else np.r_[rng.random(), 0.0, 0.0]
        b = b / b.sum() if b.sum() > 0 else np.r_[1.0, 0, 0]
        b = np.roll(b, rng.integers(3))
        y = b @ tri[j]
        kind = rng.integers(4)
        h = s * 10.0 ** rng.uniform(-4, 1)
        if kind == 0:                      # in front of / touching the panel
            x = y + h * a
        elif kind == 1:                    # beside it, in or near its plane
            x = y + s * 10.0 ** rng.uniform(-3, 1) * tangent(a) + rng.choice([0.0, h * 1e-2, h]) * a
        elif kind == 2 and len(near):      # on the scene's surfaces near the emitters
            t = V[near[rng.integers(len(near))]]
            x = rng.dirichlet([1, 1, 1]) @ t
            nn = np.cross(t[1] - t[0], t[2] - t[0])
            nn /= np.linalg.norm(nn) + 1e-300
            if nn @ (y - x) < 0:
                nn = -nn
            X.append(x), Nn.append(nn), tag.append("surface")
            continue
        else:                              # behind / grazing below the panel plane
            x = y - h * 1e-2 * a + s * rng.uniform(0, 3) * tangent(a)
        r = rng.random()
        nn = -a if r < 0.35 else tangent(a) if r < 0.65 else rand_normal(a)
        X.append(x), Nn.append(nn), tag.append(["front", "beside", "surface", "below"][kind])
    return np.array(X), np.array(Nn), np.array(tag)


# ---------------------------------------------------------------- the tree's pmf

def tree_pmfs(tree, X, Nn, chunk=64):
    """(m, N) the code's own `pmf` for every light at every point (float32, as rendering uses)."""
    from jaxmcv.lights import pmf

    @jax.jit
    def f(P, Q):
        ls = jnp.arange(tree.num_lights)
        return jax.vmap(lambda p, n: jax.vmap(lambda l: pmf(tree, p, n, l))(ls))(P, Q)

    out = []
    for i in range(0, len(X), chunk):
        P = jnp.asarray(X[i:i + chunk], jnp.float32)
        Q = jnp.asarray(Nn[i:i + chunk], jnp.float32)
        k = P.shape[0]
        if k < chunk:   # one compiled shape
            P = jnp.concatenate([P, jnp.tile(P[:1], (chunk - k, 1))])
            Q = jnp.concatenate([Q, jnp.tile(Q[:1], (chunk - k, 1))])
        out.append(np.asarray(f(P, Q), np.float64)[:k])
    return np.concatenate(out)


def ratios(C, Pm, rel=1e-12):
    """Per point: min over lights with c > rel Σc of R = p Σc / c, and E[w²] = Σ share² / p."""
    S = C.sum(1, keepdims=True)
    live = C > rel * S
    R = np.where(live, Pm * S / np.where(live, C, 1.0), np.inf)
    share = C / np.where(S > 0, S, 1.0)
    ew2 = np.where(live, share ** 2 / np.where(Pm > 0, Pm, 1e-300), 0.0).sum(1)
    ok = S[:, 0] > 0
    return R.min(1)[ok], ew2[ok], np.argmin(R, 1)[ok], ok


def measure(scene, X, Nn, two_sided_receiver, lit=1e-3):
    """Row of the table: (points, min R, 0.1% R, median R, min R over lit points, uniform min R)."""
    C = contributions(scene.lights, X, Nn, two_sided_receiver)
    Pm = tree_pmfs(scene.light_tree, X, Nn)
    r, _, _, ok = ratios(C, Pm)
    ru, _, _, _ = ratios(C, np.full_like(C, 1.0 / scene.num_lights))
    S = C.sum(1)[ok]
    bright = S >= lit * np.median(S)
    zero_pmf = int(((C > 1e-12 * C.sum(1, keepdims=True)) & (Pm <= 0)).sum())
    return (int(ok.sum()), r.min(), np.quantile(r, 1e-3), np.median(r), r[bright].min(), ru.min(), zero_pmf)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=600)
    ap.add_argument("--scenes", nargs="*", default=SCENES)
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    import jaxmcv
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"# {args.label} device: {cpu}; JAX {jax.__version__}; jaxmcv from {jaxmcv.__file__}; "
          f"{args.points} points per scene")
    print("| scene | lights | receiver | points | min R | 0.1% R | median R | min R, lit points | "
          "uniform min R | pmf 0 where c > 0 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenes:
        t0 = time.perf_counter()
        scene = jaxmcv.load_scene(name)
        X, Nn, _ = near_points(scene, args.points)
        short = name.split("/")[-3] if "/" in name else name
        for two in (False, True):
            m, rmin, rq, rmed, rlit, ru, z = measure(scene, X, Nn, two)
            print(f"| {short} | {scene.num_lights} | {'two-sided' if two else 'one-sided'} | {m} | {rmin:.3g} | "
                  f"{rq:.3g} | {rmed:.3g} | {rlit:.3g} | {ru:.3g} | {z} |", flush=True)
        print(f"#   {short}: {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
