"""How fast does jaxmcv cast rays: the JAX tracer against Embree, same rays, same machine, same run.

Question: rays/s of `jaxmcv.trace` (closest hit) and `jaxmcv.occluded` (any hit) for
tracer="jax" and tracer="embree" (Embree behind `jax.pure_callback`, jaxmcv.geometry._embree) on
  1. the Cornell box (built-in "cornell-box"),
  2. staircase2 (../shared/scenes/staircase2/pbrt-v4/scene-v4.pbrt, ~31k triangles + 5 disks),
  3. a generated heightfield of ~1M triangles (708 x 708 vertices),
for four ray sets of N rays each:
  - coherent closest: primary camera rays in scan order,
  - coherent occlusion: shadow rays from the primary hits to one point on the first light,
  - incoherent closest: uniform random directions from area-sampled surface points,
  - incoherent occlusion: segments between two random surface points (tmax = 1 - 1e-4).
Origins on surfaces are offset by 1e-4 of the scene's extent along the normal, towards the ray.

Method: host builds and JAX compilation timed separately (jit lower + compile); one warm-up call;
the tracers' answers are compared before any timing (same primitive, t, occlusion); then `runs`
rounds in which JAX, Embree on 1 host thread and Embree on its default threads
(`_embree.num_threads()`: every usable core) each run once, in rotating order, so that the shared
machine's noise hits all three alike; `block_until_ready`; median over the rounds.

    python benchmarks/raycast.py            # the official run; writes its table into RESULTS.md
    python benchmarks/raycast.py --quick    # smoke run: small mesh, 4096 rays, nothing written
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from _host import cpu_model, loadavg, usable_cores  # noqa: E402
from _common import write_section  # noqa: E402
import jaxmcv  # noqa: E402
from jaxmcv.geometry import _embree  # noqa: E402

SCENES = REPO.parent / "shared" / "scenes"
STAIRCASE = SCENES / "staircase2" / "pbrt-v4" / "scene-v4.pbrt"
CORNELL_PBRT = SCENES / "cornell-box" / "pbrt-v4" / "scene-v4.pbrt"
SECTION = "## Ray casting (benchmarks/raycast.py)"


# --------------------------------------------------------------------------------------------
# scenes


@dataclasses.dataclass
class Bench:
    name: str
    tris: np.ndarray  # (T, 3, 3) float32, what both tracers intersect
    camera_to_world: np.ndarray  # (4, 4)
    tan_half_fov: float
    resolution: tuple[int, int]
    light: np.ndarray  # (3,) target of the coherent shadow rays
    jax_scene: object  # a Scene with tracer="jax", or None when the JAX tracer is not available
    embree_scene: object  # a Scene with tracer="embree" (or a stand-in holding the vertices)
    build_s: dict  # host build times


class _SoupScene:
    """Stand-in for a Scene until the scene builder works: just what the Embree backend reads."""

    def __init__(self, vertices, handle):
        from jaxmcv.scene import SceneInfo

        self.vertices = jnp.asarray(vertices)
        self.info = SceneInfo(name="soup", source="bench", warnings=(), bounds=((0.0,) * 3, (0.0,) * 3),
                              handle=handle)
        self.tracer = "embree"


def _raw_triangles(raw) -> np.ndarray:
    tris = [np.asarray(m.positions, np.float64)[np.asarray(m.indices)] for m in raw.meshes]
    tris = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    area2 = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    return tris[area2 > 0].astype(np.float32)  # build_scene drops zero-area triangles too


def _light_point(raw, tris) -> np.ndarray:
    for m in raw.meshes:
        if m.emission is not None and len(m.indices):
            p = np.asarray(m.positions, np.float64)[np.asarray(m.indices)[0]]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            return (p.mean(0) + 1e-3 * n / max(np.linalg.norm(n), 1e-30)).astype(np.float32)  # emitting side
    for d in raw.disks:
        if d.emission is not None:
            return (np.asarray(d.center) + 1e-3 * np.asarray(d.normal)).astype(np.float32)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    return ((lo + hi) / 2).astype(np.float32)


def _heightfield(n: int):
    from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, look_at

    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="xy")
    z = (0.15 * np.sin(5 * x) * np.cos(4 * y) + 0.05 * np.sin(17 * x + 3 * y) + 0.02 * np.cos(31 * y - 7 * x)
         + 0.01 * np.sin(63 * x) * np.sin(57 * y))
    P = np.stack([x, y, z], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    cam = RawCamera(look_at((0.0, -2.3, 1.5), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), 45.0, (512, 512), "bench")
    raw = RawScene(meshes=[RawMesh(P, F, 0, source="bench heightfield")],
                   materials=[RawMaterial("diffuse", name="ground")], camera=cam,
                   name=f"heightfield {n}x{n}", source="benchmarks/raycast.py heightfield")
    return raw, np.array([0.3, 0.2, 1.5], np.float32)


def load_bench(name: str, spec, *, raw=None, light=None) -> Bench:
    from jaxmcv.scene import build_scene, load_raw

    t0 = time.perf_counter()
    if raw is None:
        raw = load_raw(spec)
    t_parse = time.perf_counter() - t0
    tris = _raw_triangles(raw)
    light = _light_point(raw, tris) if light is None else light
    build = {"parse": t_parse}
    jax_scene = embree_scene = None
    try:
        t0 = time.perf_counter()
        jax_scene = build_scene(raw, tracer="jax")
        build["scene+bvh"] = time.perf_counter() - t0
    except ImportError as e:  # the JAX tracer's BVH builder is not there yet
        print(f"  [{name}] no JAX scene ({e}); timing Embree only", flush=True)
    _embree.clear()
    t0 = time.perf_counter()
    handle = _embree.register(tris)
    build["embree"] = time.perf_counter() - t0
    if jax_scene is not None:
        tris = np.asarray(jax_scene.vertices)
        handle = _embree.register(tris)
        info = dataclasses.replace(jax_scene.info, handle=handle)
        embree_scene = dataclasses.replace(jax_scene, tracer="embree", info=info)
        cam = jax_scene.camera
        M, tan, res = np.asarray(cam.camera_to_world, np.float64), float(cam.tan_half_fov), cam.resolution
    else:
        embree_scene = _SoupScene(tris, handle)
        M = np.asarray(raw.camera.camera_to_world, np.float64)
        tan, res = math.tan(math.radians(raw.camera.fov) / 2), raw.camera.resolution
    return Bench(name, tris, M, tan, tuple(res), np.asarray(light, np.float32), jax_scene, embree_scene, build)


# --------------------------------------------------------------------------------------------
# rays


def camera_rays(b: Bench, n: int):
    W0, H0 = b.resolution
    s = math.sqrt(n / (W0 * H0))
    W, H = max(1, math.ceil(W0 * s)), max(1, math.ceil(H0 * s))
    short = min(W, H)
    i, j = np.meshgrid(np.arange(W), np.arange(H), indexing="xy")
    x = (2 * (i + 0.5) / W - 1) * b.tan_half_fov * W / short
    y = (1 - 2 * (j + 0.5) / H) * b.tan_half_fov * H / short
    d_cam = np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3)
    keep = np.linspace(0, W * H - 1, n).round().astype(np.int64)  # n rays, still in scan order
    d = d_cam[keep] @ b.camera_to_world[:3, :3].T
    o = np.broadcast_to(b.camera_to_world[:3, 3], d.shape)
    return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)


def _extent(tris):
    p = tris.reshape(-1, 3)
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def surface_points(tris, n, rng):
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    k = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tris[k].astype(np.float64)
    p = (1 - u - v)[:, None] * t[:, 0] + u[:, None] * t[:, 1] + v[:, None] * t[:, 2]
    nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _offset(p, nrm, d, eps):
    side = np.sign(np.sum(nrm * d, 1))
    side = np.where(side == 0, 1.0, side)
    return p + (eps * side)[:, None] * nrm


def ray_sets(b: Bench, n: int, seed: int = 0):
    """The four ray sets: name -> (query, origins, directions, tmax or None)."""
    rng = np.random.default_rng(seed)
    eps = 1e-4 * _extent(b.tris)
    sets = {}
    o, d = camera_rays(b, n)
    sets["coherent"] = ("closest", o, d, None)
    # shadow rays from the primary hits (scan order kept; misses replaced by the hits that follow)
    t, prim, b1, b2 = (np.asarray(x) for x in _embree.closest(b.embree_scene, o, d))
    hit = np.flatnonzero(prim >= 0)
    if hit.size == 0:
        raise RuntimeError(f"{b.name}: no primary ray hits the scene")
    idx = hit[np.minimum(np.searchsorted(hit, np.arange(n)), hit.size - 1)]
    p = o[idx].astype(np.float64) + t[idx, None].astype(np.float64) * d[idx]
    tri = b.tris[prim[idx]].astype(np.float64)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ds = b.light[None].astype(np.float64) - p
    os_ = _offset(p, nrm, ds, eps)
    ds = b.light[None] - os_
    sets["coherent shadow"] = ("occluded", os_.astype(np.float32), ds.astype(np.float32),
                               np.full(n, 1 - 1e-4, np.float32))
    # incoherent: uniform directions from random surface points
    p, nrm = surface_points(b.tris, n, rng)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sets["incoherent"] = ("closest", _offset(p, nrm, d, eps).astype(np.float32), d.astype(np.float32), None)
    # incoherent segments between two surface points
    q, _ = surface_points(b.tris, n, rng)
    o = _offset(p, nrm, q - p, eps)
    sets["incoherent segment"] = ("occluded", o.astype(np.float32), (q - o).astype(np.float32),
                                  np.full(n, 1 - 1e-4, np.float32))
    return sets


# --------------------------------------------------------------------------------------------
# tracers


def tracer_fns(query: str):
    """jit-able fn(scene, o, d[, tmax]) through the public API (falls back to the backend module)."""
    public = hasattr(jaxmcv, "trace")
    try:
        jaxmcv.trace  # noqa: B018 - the lazy import may fail while the tracer is being written
    except (ImportError, AttributeError):
        public = False

    if query == "closest":
        def embree(scene, o, d):
            if public and not isinstance(scene, _SoupScene):
                h = jaxmcv.trace(scene, o, d)
                return h.t, h.primitive
            t, prim, _, _ = _embree.closest(scene, o, d)
            return t, prim

        def jx(scene, o, d):
            h = jaxmcv.trace(scene, o, d)
            return h.t, h.primitive
    else:
        def embree(scene, o, d, tmax):
            if public and not isinstance(scene, _SoupScene):
                return jaxmcv.occluded(scene, o, d, tmax)
            return _embree.any_hit(scene, o, d, tmax)

        def jx(scene, o, d, tmax):
            return jaxmcv.occluded(scene, o, d, tmax)
    return jx, embree, public


def backend_fn(query: str):
    """The Embree backend alone (no analytic shapes, no Hit assembly): `_embree.closest` / `any_hit`."""
    if query == "closest":
        return lambda scene, o, d: _embree.closest(scene, o, d)[:2]
    return _embree.any_hit


def _compile(fn, scene, args):
    if isinstance(scene, _SoupScene):  # not a pytree: close over it
        f = jax.jit(lambda *a: fn(scene, *a))
        t0 = time.perf_counter()
        c = f.lower(*args).compile()
        return (lambda *a: c(*a)), time.perf_counter() - t0
    f = jax.jit(fn)
    t0 = time.perf_counter()
    c = f.lower(scene, *args).compile()
    return (lambda *a: c(scene, *a)), time.perf_counter() - t0


def _timed(f, args):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t0


def agreement(query, a, b):
    """(fraction of rays that agree, fraction with the same primitive or occlusion answer).

    Closest: rays agree when they pick the same primitive, both miss, or hit at t within 1e-4
    relative (a tie between coplanar or edge-sharing triangles, which either answer resolves).
    """
    if query == "closest":
        (ta, pa), (tb, pb) = [tuple(np.asarray(x) for x in r) for r in (a, b)]
        same = pa == pb
        with np.errstate(invalid="ignore"):
            tie = (pa >= 0) & (pb >= 0) & (np.abs(ta - tb) <= 1e-4 * np.maximum(np.abs(tb), 1e-30))
        return float((same | tie).mean()), float(same.mean())
    same = float((np.asarray(a) == np.asarray(b)).mean())
    return same, same


def measure(b: Bench, sets, runs: int, min_agree: float):
    rows = []
    for set_name, (query, o, d, tmax) in sets.items():
        args = (jnp.asarray(o), jnp.asarray(d)) + (() if tmax is None else (jnp.asarray(tmax),))
        n = o.shape[0]
        jx, em, public = tracer_fns(query)
        f_em, c_em = _compile(em, b.embree_scene, args)
        f_raw, _ = _compile(backend_fn(query), b.embree_scene, args)
        f_jx = c_jx = None
        if b.jax_scene is not None and public:
            f_jx, c_jx = _compile(jx, b.jax_scene, args)
        # warm-up and correctness check before any timing
        _embree.set_num_threads(None)
        r_em = jax.block_until_ready(f_em(*args))
        if query == "occluded":
            frac_occ = float(np.asarray(r_em).mean())
        else:
            frac_occ = float((np.asarray(r_em[1]) >= 0).mean())
        agree = same_prim = None
        if f_jx is not None:
            agree, same_prim = agreement(query, jax.block_until_ready(f_jx(*args)), r_em)
            if agree < min_agree:
                raise SystemExit(f"{b.name} / {set_name}: the tracers agree on only {agree:.4%} of the rays "
                                 f"(needed {min_agree:.2%}); not timing")
        jax.block_until_ready(f_raw(*args))
        times = {"jax": [], "embree1": [], "embreeN": [], "raw": []}
        tracers = [("embree1", f_em, 1), ("embreeN", f_em, None), ("raw", f_raw, None)]
        if f_jx is not None:
            tracers.insert(0, ("jax", f_jx, None))
        for r in range(runs):
            k = r % len(tracers)
            for key, f, threads in tracers[k:] + tracers[:k]:  # rotate who goes first
                _embree.set_num_threads(threads)
                times[key].append(_timed(f, args))
        _embree.set_num_threads(None)
        med = {k: statistics.median(v) for k, v in times.items() if v}
        rows.append(dict(scene=b.name, T=int(b.tris.shape[0]), rays=set_name, query=query, n=n,
                         hit=frac_occ, compile_jax=c_jx, compile_embree=c_em, agree=agree, same=same_prim,
                         **{f"rps_{k}": n / v for k, v in med.items()}, spread={k: (min(v), max(v)) for k, v in
                                                                                 times.items() if v}))
        rj = rows[-1].get("rps_jax")
        r = rows[-1]
        print(f"  {set_name:20s} {query:8s} hit {frac_occ:5.1%}  JAX {_m(rj):>9s}  Embree 1T "
              f"{_m(r['rps_embree1']):>9s}  {_embree.num_threads()}T {_m(r['rps_embreeN']):>9s}  "
              f"backend {_m(r['rps_raw']):>9s}"
              + (f"  agree {agree:.4%} (same primitive {same_prim:.4%})" if agree is not None else ""), flush=True)
    return rows


def _m(rps):
    return "—" if rps is None else f"{rps / 1e6:.3f} M" if rps >= 1e5 else f"{rps / 1e3:.1f} k"


# --------------------------------------------------------------------------------------------
# report


def _jaxlib_version() -> str:
    try:
        import jaxlib

        return jaxlib.__version__
    except Exception:  # pragma: no cover
        return "?"


def header(args) -> list[str]:
    try:
        import embreex
        ev = embreex.__version__
    except Exception:  # pragma: no cover
        ev = "not installed"
    cores = usable_cores()
    return [
        f"- device: {jax.devices()} · JAX {jax.__version__} (jaxlib {_jaxlib_version()})",
        f"- CPU: {cpu_model()} · {cores} usable cores (os.cpu_count() = {os.cpu_count()}) · "
        f"Python {platform.python_version()}",
        f"- Embree: embreex {ev}, robust scene; Embree nT = {_embree.num_threads()} host threads "
        "(the backend's default)",
        f"- {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z} · N = {args.n} rays per measurement, "
        f"median of {args.runs} interleaved rounds",
        f"- XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r} · load average at start (1/5/15 min): "
        + loadavg() + " (a shared machine: other jobs run beside this one)",
    ]


def table(rows) -> list[str]:
    out = ["| scene | triangles | rays | query | hit/occl. | JAX compile s | JAX rays/s | Embree 1T rays/s "
           "| Embree nT rays/s | JAX/Embree 1T | JAX/Embree nT | Embree backend nT rays/s | agree |",
           "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        rj = r.get("rps_jax")
        ratio1 = f"{rj / r['rps_embree1']:.2g}" if rj else "—"
        ration = f"{rj / r['rps_embreeN']:.2g}" if rj else "—"
        comp = f"{r['compile_jax']:.2f}" if r["compile_jax"] is not None else "—"
        agree = f"{r['agree']:.3%}" if r["agree"] is not None else "—"
        if r["agree"] is not None and r["query"] == "closest":
            agree += f" ({r['same']:.3%})"
        out.append(f"| {r['scene']} | {r['T']:,} | {r['rays']} | {r['query']} | {r['hit']:.1%} | {comp} "
                   f"| {_m(rj)} | {_m(r['rps_embree1'])} | {_m(r['rps_embreeN'])} | {ratio1} | {ration} "
                   f"| {_m(r['rps_raw'])} | {agree} |")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 4096 rays, 3 rounds, a 32k-triangle mesh")
    ap.add_argument("--log2-rays", type=int, default=None, help="N = 2^k rays per measurement (default 17)")
    ap.add_argument("--runs", type=int, default=None, help="timed rounds (default 5)")
    ap.add_argument("--scenes", default="cornell,staircase,mesh", help="comma list of cornell, staircase, mesh")
    ap.add_argument("--grid", type=int, default=None, help="heightfield vertices per side (default 708: ~1M tris)")
    ap.add_argument("--min-agree", type=float, default=0.995, help="fraction of rays the tracers must agree on")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    args.n = 2 ** (args.log2_rays if args.log2_rays is not None else (12 if args.quick else 17))
    args.runs = args.runs if args.runs is not None else (3 if args.quick else 5)
    grid = args.grid if args.grid is not None else (128 if args.quick else 708)
    write = args.write if args.write is not None else not args.quick
    if not _embree.available():
        raise SystemExit("embreex is not installed: pip install 'jaxmcv[embree]'")

    head = header(args)
    print("\n".join(head), flush=True)
    rows = []
    for key in args.scenes.split(","):
        t0 = time.perf_counter()
        if key == "cornell":
            try:
                b = load_bench("cornell-box", "cornell-box")
            except Exception as e:  # the built-in is not there: the pbrt file
                print(f"  built-in cornell-box failed ({e}); using {CORNELL_PBRT}")
                b = load_bench("cornell-box", CORNELL_PBRT)
        elif key == "staircase":
            b = load_bench("staircase2", STAIRCASE)
        elif key == "mesh":
            raw, light = _heightfield(grid)
            b = load_bench(f"heightfield {grid}²", None, raw=raw, light=light)
        else:
            raise SystemExit(f"--scenes: unknown scene {key!r}; expected cornell, staircase or mesh")
        builds = ", ".join(f"{k} {v:.2f} s" for k, v in b.build_s.items())
        print(f"{b.name}: {b.tris.shape[0]:,} triangles ({builds}; loaded in {time.perf_counter() - t0:.1f} s)",
              flush=True)
        rows += measure(b, ray_sets(b, args.n), args.runs, args.min_agree)

    head.append("- load average at end: " + loadavg())
    cmd = "python " + " ".join(shlex.quote(a) for a in ["benchmarks/raycast.py"] + (argv or sys.argv[1:]))
    lines = [f"Command: `{cmd}`", ""] + head + [""] + table(rows) + [
        "",
        "rays/s = N / median wall time of one jitted call (block_until_ready), host→device copies excluded. "
        "JAX and Embree columns go through the public `jaxmcv.trace` / `jaxmcv.occluded` (scene.tracer = "
        "\"jax\" / \"embree\"): both include the analytic shapes (staircase2's 5 disks) and the Hit assembly "
        "(normal, material). \"Embree backend\" is `_embree.closest` / `any_hit` alone, default threads. "
        "Embree nT splits the batch over the backend's host threads (embreex casts one ray at a time and "
        "releases the GIL around each Embree call). hit/occl. = fraction of rays that hit (closest) or are "
        "occluded. agree = fraction of rays with the same answer: for closest, the same primitive or a hit at "
        "the same t within 1e-4 relative (in brackets: the same primitive).",
    ]
    if not any(r.get("rps_jax") for r in rows):
        lines += ["", "**The JAX tracer was not available in this checkout** (`jaxmcv.trace` / `build_bvh` not "
                  "importable yet): only the Embree columns were measured."]
    print()
    print("\n".join(lines))
    if write:
        write_section(SECTION, lines)


if __name__ == "__main__":
    main()
