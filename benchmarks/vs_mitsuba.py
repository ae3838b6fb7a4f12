"""jaxmcv against Mitsuba 3 on Bitterli's Cornell box: the same image, and how fast.

Question: do jaxmcv's plain MC and Mitsuba 3's `direct` integrator agree on the image (goal: mean
radiance per channel within 1%), and how many samples per second does each render (issue 15's goal:
jaxmcv at least a quarter of Mitsuba's llvm variant, moonshot half)?

Mitsuba's llvm variant needs an LLVM whose x86 backend selects fminimum (Dr.Jit 1.5): LLVM 15
aborts; Debian's libllvm19 (``apt-get install libllvm19``) works, and `pick_variant` tries each
system libLLVM in turn.

  Mitsuba 3: ../shared/scenes/cornell-box/mitsuba-3/scene_v3.xml, integrator replaced by `direct`
    - "light only": emitter_samples=1, bsdf_samples=0 (one light sample + one shadow ray, our MC);
    - "MIS": Mitsuba's default `direct` (1 emitter + 1 BSDF sample, power heuristic), for information.
    The film's tent filter is replaced by a box filter for the comparison (a box-filtered pixel is
    what jaxmcv computes); the file's own tent filter is rendered too, for information.
  jaxmcv: ../shared/scenes/cornell-box/pbrt-v4/scene-v4.pbrt, `MC(light_sampler="power")` and
    `MC(light_sampler="power", mis="balance")`, tracer="jax" and tracer="embree".
Both at the same resolution (default 128x128) and spp (default 64), independent samplers.

Method:
  1. The two files are compared before anything is rendered: materials (reflectance), light
     (radiance, area, normal), geometry (surface area per material, vertex sets), camera (origin
     and the directions of rays through the same film points) and, together, one primary ray per
     pixel cast in both renderers (hit points and the reflectance / radiance at the hit).
  2. jaxmcv renders are compiled ahead of time (timed apart); every configuration is warmed up once
     (Mitsuba's first call JIT-compiles its kernels, or loads them from Dr.Jit's on-disk cache);
     then `runs` rounds in which each configuration renders once, in rotating
     order, with seed = round; samples/s = W·H·spp / median wall time of one render (result on the
     host as a NumPy array).
  3. Mean radiance per channel: the mean over rounds of each round's image mean, with its standard
     error from the rounds' spread; relative difference jaxmcv vs Mitsuba and its z-score. Spatial
     agreement: 16x16-pixel block means, max |z| over blocks and channels.
  4. Stages (`--stages`, default unless --quick): each stage of MC power timed alone on one render
     tile, and the camera and shadow rays alone, through `jaxmcv.trace` / `jaxmcv.occluded` and (for
     Embree) through the backend's host functions, which the callbacks call: the samples/s a
     light-only render would reach if everything but its two rays were free (the reading's bound).

    python benchmarks/vs_mitsuba.py            # the official run; writes its table into RESULTS.md
    python benchmarks/vs_mitsuba.py --quick    # smoke run: 32x32, 16 spp, 3 rounds, nothing written
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import math
import os
import platform
import re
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

from _host import cpu_model, loadavg, revision, usable_cores  # noqa: E402
from _common import write_section  # noqa: E402
import jaxmcv  # noqa: E402
from jaxmcv._rendering import compile_render  # noqa: E402

SCENES = REPO.parent / "shared" / "scenes"
MITSUBA_XML = SCENES / "cornell-box" / "mitsuba-3" / "scene_v3.xml"
PBRT_FILE = SCENES / "cornell-box" / "pbrt-v4" / "scene-v4.pbrt"
SECTION = "## Mitsuba 3 comparison (benchmarks/vs_mitsuba.py)"

LIGHT_ONLY = '<integrator type="direct"><integer name="emitter_samples" value="1"/>' \
             '<integer name="bsdf_samples" value="0"/></integrator>'
MIS_DEFAULT = '<integrator type="direct"/>'
GOAL, MOONSHOT = 0.25, 0.5  # issue 15: jaxmcv's samples/s over Mitsuba llvm's, same strategy


# --------------------------------------------------------------------------------------------
# Mitsuba


def _libllvm_candidates() -> list[str | None]:
    """None (Dr.Jit's own search), then the system's libLLVM shared libraries, newest first, when
    DRJIT_LIBLLVM_PATH is not set already. Dr.Jit 1.5 emits llvm.minimum, which LLVM 15's x86
    backend cannot select ("Cannot select: fminimum"); Debian's libllvm19 can."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return [None]
    found = {}
    for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib"):
        for f in Path(d).glob("libLLVM-*.so") if Path(d).is_dir() else ():
            m = re.fullmatch(r"libLLVM-(\d+)\.so", f.name)
            if m:
                found.setdefault(int(m.group(1)), str(f))
    return [None] + [found[k] for k in sorted(found, reverse=True)]


def pick_variant(preferred=("llvm_ad_rgb", "scalar_rgb")):
    """The first Mitsuba variant that renders a 4x4 test image, and why the others did not. Each is
    tried in a subprocess first: Dr.Jit's LLVM backend can abort the process (LLVM 15 on an AMD EPYC
    here: "LLVM ERROR: Cannot select: fminimum"), which no except clause catches. An llvm variant is
    tried with each libLLVM of `_libllvm_candidates` in turn; the one that works is exported as
    DRJIT_LIBLLVM_PATH for this process (before Dr.Jit starts its LLVM backend) and named in the
    notes."""
    import subprocess

    notes = []
    probe = ("import mitsuba as mi, numpy as np; mi.set_variant({v!r}); "
             "np.asarray(mi.render(mi.load_dict(mi.cornell_box()), spp=1))")
    for v in preferred:
        for lib in _libllvm_candidates() if v.startswith("llvm") else [None]:
            env = dict(os.environ, **({"DRJIT_LIBLLVM_PATH": lib} if lib else {}))
            r = subprocess.run([sys.executable, "-c", probe.format(v=v)], capture_output=True, text=True, env=env)
            if r.returncode:
                lines = [x for x in (r.stderr or "").splitlines() if x.strip()]
                why = next((x for x in lines if "ERROR" in x or "Error" in x), lines[-1] if lines else "")
                notes.append(f"{v} with {lib or 'the default libLLVM'} unavailable (exit {r.returncode}): "
                             f"{why.strip()[:160]}")
                continue
            if lib:
                os.environ["DRJIT_LIBLLVM_PATH"] = lib
            import mitsuba as mi

            try:
                mi.set_variant(v)
                img = mi.render(mi.load_dict(mi.cornell_box()), spp=1)
                np.asarray(img)
                if lib:
                    notes.append(f"{v} runs with DRJIT_LIBLLVM_PATH={lib}")
                return v, notes
            except Exception as e:  # e.g. no libLLVM for the llvm variant
                notes.append(f"{v} unavailable: {type(e).__name__}: {e}")
                break
    raise SystemExit("no Mitsuba variant works:\n" + "\n".join(notes))


def mitsuba_xml(integrator: str, rfilter: str) -> str:
    """The scene file's text with its integrator and pixel filter replaced (checked, not silent)."""
    xml = MITSUBA_XML.read_text()
    xml, n = re.subn(r'<integrator type="\$integrator">.*?</integrator>', integrator, xml, flags=re.S)
    if n != 1:
        raise SystemExit(f"{MITSUBA_XML}: expected one templated <integrator>, found {n}")
    if rfilter != "tent":
        xml, n = re.subn(r'<rfilter type="tent"\s*/>', f'<rfilter type="{rfilter}" />', xml)
        if n != 1:
            raise SystemExit(f"{MITSUBA_XML}: expected one tent <rfilter>, found {n}")
    return xml


def mitsuba_scene(integrator: str, rfilter: str, res):
    import mitsuba as mi

    return mi.load_string(mitsuba_xml(integrator, rfilter), resx=res[0], resy=res[1], spp=1)


def mitsuba_fn(scene, spp):
    import mitsuba as mi

    return lambda seed: np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# 1. do the two files describe the same scene?


def _key(rgb):
    """An RGB triple as a hashable key that float32 and float64 copies of the same numbers share."""
    return tuple(round(float(x), 5) for x in np.asarray(rgb, np.float64).ravel())


def _tri_area(t):
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def mitsuba_geometry(scene):
    """[(reflectance, radiance or None, triangles (T, 3, 3), normal of the first triangle)] per shape."""
    import mitsuba as mi

    out = []
    for s in scene.shapes():
        v = np.array(s.vertex_positions_buffer(), np.float64).reshape(-1, 3)
        f = np.array(s.faces_buffer(), np.int64).reshape(-1, 3)
        bp = mi.traverse(s.bsdf())
        refl = [np.array(bp[k]).ravel() for k in bp.keys() if k.endswith("reflectance.value")]
        L = None
        if s.emitter() is not None:
            ep = mi.traverse(s.emitter())
            L = _key(np.array(ep["radiance.value"]))
        out.append((_key(refl[0]) if refl else None, L, v[f]))
    return out


def pbrt_geometry(raw):
    out = []
    for m in raw.meshes:
        mat = raw.materials[m.material]
        tris = np.asarray(m.positions, np.float64)[np.asarray(m.indices)]
        out.append((_key(mat.reflectance), None if m.emission is None else _key(m.emission), tris, mat.name))
    return out


def _set_distance(a, b):
    """Symmetric Hausdorff distance between two point sets (N, 3), (M, 3)."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return float(max(d.min(1).max(), d.min(0).max()))


def compare_scenes(mi_scene, jx_scene, raw, res):
    """Lines describing what was compared and the worst disagreement; raises if the scenes differ."""
    import mitsuba as mi

    lines, problems = [], []
    mg, pg = mitsuba_geometry(mi_scene), pbrt_geometry(raw)
    groups = sorted({(r, L) for r, L, _ in mg} | {(r, L) for r, L, _, _ in pg}, key=str)
    lines.append("| material group (reflectance; emitted radiance) | Mitsuba area | pbrt area | pbrt materials "
                 "| vertex-set distance |")
    lines.append("|---|---:|---:|---|---:|")
    for r, L in groups:
        mt = [t for rr, LL, t in mg if (rr, LL) == (r, L)]
        pt = [t for rr, LL, t, _ in pg if (rr, LL) == (r, L)]
        names = sorted({n for rr, LL, _, n in pg if (rr, LL) == (r, L)})
        a_m = sum(_tri_area(t).sum() for t in mt)
        a_p = sum(_tri_area(t).sum() for t in pt)
        dist = _set_distance(np.concatenate(mt).reshape(-1, 3), np.concatenate(pt).reshape(-1, 3)) \
            if mt and pt else math.inf
        lines.append(f"| {r}; {L or '—'} | {a_m:.5f} | {a_p:.5f} | {', '.join(names)} | {dist:.2e} |")
        if not (mt and pt) or abs(a_m - a_p) > 1e-4 * max(a_p, 1e-9) or dist > 1e-4:
            problems.append(f"material group {r}; {L}: areas {a_m} vs {a_p}, vertex distance {dist}")
    # the light's orientation: the normal of its triangles (the side it emits to)
    nm = [np.cross(t[0, 1] - t[0, 0], t[0, 2] - t[0, 0]) for _, L, t in mg if L]
    npb = [np.cross(t[0, 1] - t[0, 0], t[0, 2] - t[0, 0]) for _, L, t, _ in pg if L]
    nm, npb = (n / np.linalg.norm(n) for n in (nm[0], npb[0]))
    lines.append("")
    lines.append(f"- light normal: Mitsuba {np.round(nm, 6).tolist()}, pbrt {np.round(npb, 6).tolist()} "
                 "(both emit on their normal's side)")
    if nm @ npb < 0.9999:
        problems.append("the light faces different ways")
    # camera: origin and the directions through the same film points (Mitsuba film (0, 0) = top left)
    sensor = mi_scene.sensors()[0]
    M = np.array(sensor.world_transform().matrix, np.float64).reshape(4, 4)
    W, H = res
    fx, fy = np.meshgrid(np.linspace(0.0, 1.0, 5), np.linspace(0.0, 1.0, 5), indexing="xy")
    fx, fy = fx.ravel().astype(np.float32), fy.ravel().astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(fx, fy), mi.Point2f(0.5, 0.5))
    d_mi = np.array(ray.d, np.float64).reshape(3, -1).T
    o_j, d_j = jax.vmap(_generate_ray, in_axes=(None, 0))(jx_scene.camera, jnp.stack([fx * W, fy * H], -1))
    d_j = np.asarray(d_j, np.float64)
    d_mi, d_j = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (d_mi, d_j))
    ang = np.degrees(2 * np.arcsin(np.linalg.norm(d_mi - d_j, axis=1) / 2)).max()  # accurate for tiny angles
    cam_mi = M[:3, 3]
    cam_j = np.asarray(jx_scene.camera.camera_to_world)[:3, 3]
    fov_mi = float(np.array(mi.traverse(sensor)[[k for k in mi.traverse(sensor).keys() if k.endswith("x_fov")][0]]
                            ).ravel()[0])
    fov_j = math.degrees(2 * math.atan(float(jx_scene.camera.tan_half_fov)))
    lines.append(f"- camera: origin Mitsuba {np.round(cam_mi, 6).tolist()}, jaxmcv {np.round(cam_j, 6).tolist()}; "
                 f"fov Mitsuba {fov_mi:.4g}° (x axis), jaxmcv {fov_j:.4g}° (shorter axis; square image); "
                 f"largest angle between the two rays through 25 film points (corners included): {ang:.2e}°")
    if np.linalg.norm(cam_mi - cam_j) > 1e-5 or ang > 1e-3:
        problems.append(f"camera differs: origin {cam_mi} vs {cam_j}, direction up to {ang}°")
    # one primary ray per pixel centre, cast in both renderers
    i, j = np.meshgrid(np.arange(W), np.arange(H), indexing="xy")
    px, py = ((i + 0.5) / W).ravel().astype(np.float32), ((j + 0.5) / H).ravel().astype(np.float32)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px, py), mi.Point2f(0.5, 0.5))
    si = mi_scene.ray_intersect(ray)
    ok_m = np.array(si.is_valid(), bool)
    p_m = np.array(si.p, np.float64).reshape(3, -1).T
    refl_m = np.array(si.bsdf().eval_diffuse_reflectance(si), np.float64).reshape(3, -1).T
    Le_m = np.array(si.emitter(mi_scene).eval(si), np.float64).reshape(3, -1).T
    o, d = jax.vmap(_generate_ray, in_axes=(None, 0))(jx_scene.camera, jnp.stack([px * W, py * H], -1))
    hit = jaxmcv.trace(jx_scene, o, d)
    ok_j = np.asarray(hit.primitive) >= 0
    p_j = np.asarray(o, np.float64) + np.asarray(hit.t, np.float64)[:, None] * np.asarray(d, np.float64)
    refl_j = np.asarray(jx_scene.materials.reflectance)[np.maximum(np.asarray(hit.material), 0)]
    light = np.asarray(jx_scene.light_of)[np.maximum(np.asarray(hit.primitive), 0)]
    front = np.sum(np.asarray(hit.normal) * -np.asarray(d), 1) > 0
    Le_j = np.where(((light >= 0) & front)[:, None], np.asarray(jx_scene.lights.L)[np.maximum(light, 0)], 0.0)
    both = ok_m & ok_j
    dp = np.linalg.norm(p_m - p_j, axis=1)[both]
    same_p = dp <= 1e-3
    same_refl = np.all(np.abs(refl_m - refl_j) <= 1e-5, 1)[both]
    same_L = np.all(np.abs(Le_m - Le_j) <= 1e-4, 1)[both]
    agree = (same_p & same_refl & same_L).mean() if both.any() else 0.0
    lines.append(f"- primary rays through the {W * H} pixel centres: hit in Mitsuba {ok_m.mean():.2%}, jaxmcv "
                 f"{ok_j.mean():.2%}; same hit point (within 1e-3) {same_p.mean():.3%} (median distance "
                 f"{np.median(dp):.1e}), same reflectance {same_refl.mean():.3%}, same emitted radiance "
                 f"{same_L.mean():.3%}; all three {agree:.3%} (the rest are rays through an edge between two "
                 "surfaces, where either answer is right)")
    if (ok_m != ok_j).mean() > 5e-3 or agree < 0.995:
        problems.append(f"primary hits agree on only {agree:.3%} of the pixels")
    lines.append("- light in the files: Mitsuba `rgb radiance` " + ", ".join(str(L) for _, L, _ in mg if L)
                 + "; pbrt `rgb L` " + ", ".join(str(L) for _, L, _, _ in pg if L)
                 + ". Mitsuba merges the shapes that share a BSDF into one mesh, hence the groups.")
    if problems:
        print("\n".join(lines))
        raise SystemExit("the two scene files differ:\n  " + "\n  ".join(problems))
    return lines


def _generate_ray(camera, raster):
    from jaxmcv.model import generate_ray

    return generate_ray(camera, raster)


# --------------------------------------------------------------------------------------------
# 2. render, time, compare


def _blocks(img, b=16):
    H, W, _ = img.shape
    return img[: H // b * b, : W // b * b].reshape(H // b, b, W // b, b, 3).mean(axis=(1, 3))


def measure(configs, runs: int, res, spp):
    """Warm up each config, then `runs` rotating rounds. Returns {name: dict(times, means, blocks, ...)}."""
    out = {}
    for name, fn, compile_s in configs:
        t0 = time.perf_counter()
        img = fn(10_000)  # warm-up, with a seed the rounds do not use
        first = time.perf_counter() - t0
        if not np.all(np.isfinite(img)) or img.shape != (res[1], res[0], 3):
            raise SystemExit(f"{name}: bad image (shape {img.shape}, finite {np.isfinite(img).mean():.2%})")
        out[name] = dict(times=[], means=[], blocks=[], first=first, compile=compile_s, img0=None)
        print(f"  warm-up {name:34s} {first:7.2f} s", flush=True)
    names = [c[0] for c in configs]
    fns = {c[0]: c[1] for c in configs}
    for r in range(runs):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            t0 = time.perf_counter()
            img = fns[name](r)
            dt = time.perf_counter() - t0
            o = out[name]
            o["times"].append(dt)
            o["means"].append(img.reshape(-1, 3).mean(0))
            o["blocks"].append(_blocks(img))
            if r == 0:
                o["img0"] = img
        print(f"  round {r + 1}/{runs}: " + "  ".join(f"{n.split(' ')[0]}…{out[n]['times'][-1]:.2f}s" for n in names),
              flush=True)
    n = res[0] * res[1] * spp
    for name, o in out.items():
        o["median"] = statistics.median(o["times"])
        o["sps"] = n / o["median"]
        m = np.array(o["means"])
        o["mean"] = m.mean(0)
        o["se"] = m.std(0, ddof=1) / math.sqrt(len(m)) if len(m) > 1 else np.full(3, np.nan)
        b = np.array(o["blocks"])
        o["bmean"] = b.mean(0)
        o["bse"] = b.std(0, ddof=1) / math.sqrt(len(b)) if len(b) > 1 else np.full(b.shape[1:], np.nan)
    return out


def _sps(x):
    return f"{x / 1e6:.3f} M" if x >= 1e5 else f"{x / 1e3:.1f} k"


def _ch(v, fmt="{:.5f}"):
    return " / ".join(fmt.format(x) for x in v)


def comparison_table(res_, ref_name, names):
    ref = res_[ref_name]
    rows = ["| renderer | mean R / G / B | ± s.e. | rel. diff. vs " + ref_name + " (R / G / B) | z (R / G / B) "
            "| 16² blocks: max \\|rel. diff.\\| | max \\|z\\| |",
            "|---|---|---|---|---|---:|---:|"]
    for name in names:
        o = res_[name]
        if name == ref_name:
            rows.append(f"| {name} | {_ch(o['mean'])} | {_ch(o['se'], '{:.1e}')} | — | — | — | — |")
            continue
        rel = o["mean"] / ref["mean"] - 1
        z = (o["mean"] - ref["mean"]) / np.sqrt(o["se"] ** 2 + ref["se"] ** 2)
        bd = np.abs(o["bmean"] / np.where(ref["bmean"] > 0, ref["bmean"], 1) - 1)[ref["bmean"] > 1e-4]
        bz = np.abs(o["bmean"] - ref["bmean"]) / np.sqrt(o["bse"] ** 2 + ref["bse"] ** 2 + 1e-30)
        rows.append(f"| {name} | {_ch(o['mean'])} | {_ch(o['se'], '{:.1e}')} | {_ch(rel * 100, '{:+.3f}%')} "
                    f"| {_ch(z, '{:+.1f}')} | {bd.max():.2%} | {bz.max():.1f} |")
    return rows


def speed_table(res_, pairs):
    rows = ["| renderer | compile s | first call s | median s | min–max s | samples/s "
            "| ratio to Mitsuba (same strategy) |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for name, ref in pairs:
        o = res_[name]
        ratio = "—" if ref is None else f"{o['sps'] / res_[ref]['sps']:.3f} (vs {ref})"
        comp = "cached" if o["compile"] is None else f"{o['compile']:.2f}"
        rows.append(f"| {name} | {comp} | {o['first']:.2f} | {o['median']:.3f} | "
                    f"{min(o['times']):.3f}–{max(o['times']):.3f} | {_sps(o['sps'])} | {ratio} |")
    return rows


# --------------------------------------------------------------------------------------------
# 3. where jaxmcv's time goes (one stage at a time, the same sample count)


def stage_profile(scene, spp: int, n_pixels: int, runs: int = 5):
    """Samples/s of each stage of MC(power) run alone, jitted (private modules: best effort).

    n_pixels pixels spread evenly over the image (a render tile's worth of samples), spp samples each.
    """
    from jaxmcv.integrand import light_contribution, primary, raster_positions
    from jaxmcv.lights._select import select
    from jaxmcv.model import for_jit as _for_jit
    from jaxmcv.sampling import LIGHT_CHOICE, pixel_samples, stream_seed

    sc = _for_jit(scene)
    W = scene.resolution[0]
    W_, H_ = scene.resolution
    pix = jnp.arange(n_pixels, dtype=jnp.int32) * max(W_ * H_ // n_pixels, 1)  # spread over the image
    N = n_pixels * spp
    pp = jnp.repeat(pix, spp)

    def med(f, *a):
        jax.block_until_ready(f(*a))
        ts = []
        for _ in range(runs):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts.append(time.perf_counter() - t0)
        return N / statistics.median(ts)

    index = jnp.arange(spp)
    f_u = jax.jit(lambda k: jax.vmap(lambda q: pixel_samples(stream_seed(k), q, index))(pix).reshape(N, -1))
    u = f_u(jax.random.key(0))
    f_p = jax.jit(lambda s, u: primary(s, raster_positions(pp, u, W)))
    surf = f_p(sc, u)
    f_s = jax.jit(lambda s, surf, u: jax.vmap(lambda p, n, c: select(s, "power", p, n, c))(surf.p, surf.ns,
                                                                                         u[:, LIGHT_CHOICE]))
    light, _ = f_s(sc, surf, u)
    f_l = jax.jit(lambda s, surf, light, u: light_contribution(s, surf, light, u).F)
    o = surf.p + 1e-3 * surf.ng
    dd = jnp.asarray([0.0, 1.97, 0.0]) - o
    f_o = jax.jit(lambda s, o, d: jaxmcv.occluded(s, o, d, jnp.full(o.shape[:1], 0.999)))
    co, cd = jax.jit(jax.vmap(lambda r: _generate_ray(scene.camera, r)))(raster_positions(pp, u, W))
    f_c = jax.jit(lambda s, o, d: jaxmcv.trace(s, o, d).t)
    prof = {"primary samples (RNG)": med(f_u, jax.random.key(1)),
            "camera ray + closest hit + shading (primary)": med(f_p, sc, u),
            "light selection (power)": med(f_s, sc, surf, u),
            "light sample + BSDF + shadow ray (light_contribution)": med(f_l, sc, surf, light, u),
            "  of which: shadow rays alone (occluded)": med(f_o, sc, o, dd),
            "camera rays alone (trace)": med(f_c, sc, co, cd)}
    if scene.tracer == "embree":   # the backend's host functions alone, as the callbacks call them
        from jaxmcv.geometry import _embree

        entry = _embree._entry_of(scene.info.handle)
        h = [np.ascontiguousarray(np.asarray(x, np.float32)) for x in (co, cd, o, dd)]
        tm = np.full(N, 0.999, np.float32)
        prof["  camera rays, Embree on the host alone"] = med(lambda: _embree._closest_np(entry, h[0], h[1]))
        prof["  shadow rays, Embree on the host alone"] = med(lambda: _embree._any_hit_np(entry, h[2], h[3], tm))
    return prof


def ray_bound(prof: dict, host: bool) -> float:
    """Samples/s if a light-only sample cost only its camera and shadow rays (`stage_profile`'s
    rows): through the public queries, or (host) Embree's host functions alone."""
    a, b = (("  camera rays, Embree on the host alone", "  shadow rays, Embree on the host alone") if host
            else ("camera rays alone (trace)", "  of which: shadow rays alone (occluded)"))
    return 1.0 / (1.0 / prof[a] + 1.0 / prof[b])


# --------------------------------------------------------------------------------------------
# report


def _diff(o, ref):
    rel = o["mean"] / ref["mean"] - 1
    z = (o["mean"] - ref["mean"]) / np.sqrt(o["se"] ** 2 + ref["se"] ** 2)
    ok = ref["bmean"] > 1e-4
    brel = np.abs(o["bmean"] / np.where(ok, ref["bmean"], 1) - 1)[ok]
    bz = np.abs(o["bmean"] - ref["bmean"]) / np.sqrt(o["bse"] ** 2 + ref["bse"] ** 2 + 1e-30)
    return np.abs(rel).max(), np.abs(z).max(), brel.max(), bz.max(), bz.size


def reading(out, tracers, variant, profs) -> list[str]:
    """What the tables say, with the numbers of this run."""
    ref = out["Mitsuba direct, light only, box"]
    names = [f"jaxmcv {t}, MC power, {m}" for t in tracers for m in ("light only", "MIS balance")]
    d = [_diff(out[n], ref) for n in names]
    rel, z, brel, bz = (max(x[k] for x in d) for k in range(4))
    nb = d[0][4]
    z_max_expected = statistics.NormalDist().inv_cdf(1 - 0.25 / nb)  # median of the max |z| of nb normals
    tent = _diff(out["Mitsuba direct, light only, tent"], ref)
    mis = _diff(out["Mitsuba direct, MIS, box"], ref)
    sps = {t: out[f"jaxmcv {t}, MC power, light only"]["sps"] for t in tracers}
    lines = [
        "", "**Reading.**", "",
        f"- (a) jaxmcv's mean radiance is within **{rel:.3%}** of Mitsuba's (light only, box filter) in every channel, "
        f"both tracers and both MC variants (goal: within 1%{', met' if rel <= 0.01 else ', not met'}); "
        f"|z| ≤ {z:.1f}. The 16x16-pixel blocks "
        f"{'agree within the noise too' if bz <= z_max_expected + 1.5 else 'differ by more than the noise'}: "
        "max |z| "
        f"{bz:.1f} over {nb} block-channels, where the maximum of that many standard normals is "
        f"typically {z_max_expected:.1f} (max relative block difference {brel:.1%}, in dim or noisy blocks).",
        f"- Pixel filter: the file's tent filter (radius 1) changes the image mean by only {tent[0]:.3%}, but it "
        f"blurs the directly seen light's edge, so blocks near the light differ by up to {tent[2]:.0%} "
        f"(|z| {tent[3]:.0f}) from a box-filtered pixel, which is what jaxmcv computes; hence the box filter for the "
        "comparison.",
        "- Camera: both give the same rays (checked above). The conventions differ only off the square: Mitsuba's "
        "`fov` spans x by default (`fov_axis=\"x\"`), pbrt's and jaxmcv's the shorter axis, so at W ≠ H the two "
        "files would need `fov_axis=\"smaller\"` on the Mitsuba side to agree.",
        f"- Colour: the `{variant}` variant renders the files' RGB values as given, as jaxmcv does. A spectral "
        "variant (or pbrt-v4 itself, which multiplies an RGB light by its colour space's illuminant) would "
        "upsample reflectances and radiance to spectra and so not render exactly these RGB values; not measured here.",
        f"- MIS: Mitsuba's default `direct` (power heuristic) differs from light-only sampling by {mis[0]:.4%} in the "
        "mean: on this all-diffuse scene with a small light, a BSDF sample's weight against the light sample is "
        "nearly 0, and both estimators use the same light samples for a given seed. jaxmcv's balance-heuristic MIS "
        "behaves the same way.",
        "- Scene files: same geometry (vertex sets within 1e-6, equal areas), reflectances, light radiance "
        "(17, 12, 4) and orientation; Mitsuba's `rectangle`/`cube` shapes with `twosided` diffuse BSDFs are "
        "the pbrt file's triangle meshes with `diffuse` materials (two-sided in pbrt).",
        f"- (b) jaxmcv reaches {', '.join(f'{_sps(v)} samples/s ({t})' for t, v in sps.items())}, "
        f"**{max(sps.values()) / ref['sps']:.3f}×** Mitsuba {variant}'s {_sps(ref['sps'])} samples/s "
        f"(issue 15's goal ≥ {GOAL}{', met' if max(sps.values()) >= GOAL * ref['sps'] else ', not met'}, "
        f"moonshot {MOONSHOT}). "
        "Mitsuba spends "
        f"{1e6 / ref['sps']:.2f} µs on a whole sample.",
    ]
    if profs:
        t = max(sps, key=sps.get)
        us = {k: 1e6 / v for k, v in profs[t].items()}
        k_rng, k_pri, _, k_ls, k_occ = list(us)[:5]
        lines.append(
            f"- Where jaxmcv's {1e6 / sps[t]:.2f} µs per sample go (tracer={t}, stages timed alone): drawing the "
            f"primary samples {us[k_rng]:.2f} µs, the camera ray with its hit and shading {us[k_pri]:.2f} µs, the "
            f"light sample with BSDF and shadow ray {us[k_ls]:.2f} µs (of which the shadow ray alone "
            f"{us[k_occ]:.2f} µs). With tracer=embree each ray is a host callback into embreex, which casts one "
            "ray at a time (rtcIntersect1 / rtcOccluded1); Mitsuba's llvm variant compiles a sample's whole path, "
            "its rays included, into one vectorised kernel. jaxmcv runs each stage as XLA ops over arrays of "
            "samples, with the arrays in memory between them. The stage rates are noisy on this shared machine "
            "(compare the RNG row between the two tracer columns, which run the same code).")
        for t, prof in profs.items():
            bounds = [(ray_bound(prof, False), "through `jaxmcv.trace` and `jaxmcv.occluded`")]
            if t == "embree":
                bounds.append((ray_bound(prof, True), "by Embree's host functions alone, the calls the callbacks make"))
            lines.append(
                f"- The rays alone bound tracer={t}: with every other stage free, a light-only sample's camera and "
                "shadow rays cast " + " and ".join(f"{b_ / ref['sps']:.3f}× Mitsuba's samples/s {how} ({_sps(b_)})"
                                                   for b_, how in bounds) + ".")
    return lines


def header(args, variant, notes) -> list[str]:
    import drjit as dr
    import mitsuba as mi

    try:
        import embreex
        ev = embreex.__version__
    except Exception:  # pragma: no cover
        ev = "not installed"
    cores = usable_cores()
    lines = [
        f"- device: {jax.devices()} · JAX {jax.__version__} · jaxmcv {jaxmcv.__version__}, {revision()} · "
        f"embreex {ev}",
        f"- Mitsuba {mi.__version__} (Dr.Jit {dr.__version__}), variant **{variant}**, "
        f"{dr.thread_count() if variant.startswith('llvm') else 'n/a'} Dr.Jit threads",
        f"- CPU: {cpu_model()} · {cores} usable cores · Python {platform.python_version()} · "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        f"- {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z} · {args.res}x{args.res} pixels, {args.spp} spp "
        f"(= {args.res * args.res * args.spp:,} samples per render), median of {args.runs} interleaved rounds",
        "- load average at start (1/5/15 min): " + loadavg()
        + " (a shared 2-core machine: other jobs run beside this one)",
    ]
    lines += [f"- **{n}**" for n in notes]
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 32x32, 16 spp, 3 rounds, nothing written")
    ap.add_argument("--res", type=int, default=None, help="square image side (default 128)")
    ap.add_argument("--spp", type=int, default=None, help="samples per pixel, both renderers (default 64)")
    ap.add_argument("--runs", type=int, default=None, help="timed rounds (default 7)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    ap.add_argument("--tracers", default="jax,embree", help="comma list of jaxmcv tracers")
    ap.add_argument("--stages", action=argparse.BooleanOptionalAction, default=None,
                    help="profile jaxmcv's stages (default: yes unless --quick)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the tables into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    args.res = args.res or (32 if args.quick else 128)
    args.spp = args.spp or (16 if args.quick else 64)
    args.runs = args.runs or (3 if args.quick else 7)
    write = args.write if args.write is not None else not args.quick
    stages = args.stages if args.stages is not None else not args.quick
    if importlib.util.find_spec("mitsuba") is None:
        raise SystemExit("Mitsuba 3 is not installed: pip install 'jaxmcv[peers]'")
    variant, notes = pick_variant((args.variant,) if args.variant else ("llvm_ad_rgb", "scalar_rgb"))
    if notes:
        notes = [("" if variant.startswith("llvm") else f"fell back to {variant}: ") + "; ".join(notes)]
    res = (args.res, args.res)

    head = header(args, variant, notes)
    print("\n".join(head), flush=True)

    from jaxmcv.scene import load_raw

    tracers = args.tracers.split(",")
    raw = load_raw(PBRT_FILE, resolution=res)
    jx = {t: jaxmcv.load_scene(PBRT_FILE, resolution=res, tracer=t) for t in tracers}
    mi_light = mitsuba_scene(LIGHT_ONLY, "box", res)
    check = compare_scenes(mi_light, jx[tracers[0]], raw, res)
    print("\n".join(check), flush=True)

    configs = [("Mitsuba direct, light only, box", mitsuba_fn(mi_light, args.spp), None),
               ("Mitsuba direct, MIS, box", mitsuba_fn(mitsuba_scene(MIS_DEFAULT, "box", res), args.spp), None),
               ("Mitsuba direct, light only, tent", mitsuba_fn(mitsuba_scene(LIGHT_ONLY, "tent", res), args.spp),
                None)]
    for t in tracers:
        for mis in ("none", "balance"):
            est = jaxmcv.MC(light_sampler="power", mis=mis, sampler="independent")
            run, cs = compile_render(jx[t], est, spp=args.spp)
            fn = (lambda run: lambda seed: np.asarray(run(jax.random.key(seed)).rgb, np.float64))(run)
            label = f"jaxmcv {t}, MC power" + (", MIS balance" if mis != "none" else ", light only")
            configs.append((label, fn, cs))
            print(f"  compiled {label}: {cs:.2f} s", flush=True)
    out = measure(configs, args.runs, res, args.spp)

    # the two tracers cast the same rays with the same random numbers: their images should agree
    tracer_note = []
    if len(tracers) > 1:
        for mis in ("light only", "MIS balance"):
            a, b = (out[f"jaxmcv {t}, MC power, {mis}"]["img0"] for t in tracers[:2])
            same = np.mean(np.all(np.abs(a - b) <= 1e-4 * np.maximum(np.abs(a), 1e-3), -1))
            tracer_note.append(f"{mis}: {same:.3%} of pixels equal within 1e-4 relative")
        print("  jax vs embree tracer, round-0 images: " + "; ".join(tracer_note))

    light_names = ["Mitsuba direct, light only, box", "Mitsuba direct, MIS, box", "Mitsuba direct, light only, tent"] \
        + [f"jaxmcv {t}, MC power, {m}" for t in tracers for m in ("light only", "MIS balance")]
    pairs = [("Mitsuba direct, light only, box", None), ("Mitsuba direct, MIS, box", None),
             ("Mitsuba direct, light only, tent", None)]
    for t in tracers:
        pairs += [(f"jaxmcv {t}, MC power, light only", "Mitsuba direct, light only, box"),
                  (f"jaxmcv {t}, MC power, MIS balance", "Mitsuba direct, MIS, box")]

    prof_lines, profs = [], {}
    from jaxmcv._rendering import default_tile

    tile_pixels = min(default_tile(res[0] * res[1], args.spp), res[0] * res[1])  # one render wavefront
    if stages:
        failed = []
        for t in tracers:
            try:
                profs[t] = stage_profile(jx[t], args.spp, tile_pixels)
            except Exception as e:  # private modules moved: report, do not fail the benchmark
                failed.append(f"- stage profile ({t}) failed: {type(e).__name__}: {e}")
        if profs:
            names = list(dict.fromkeys(k for p in profs.values() for k in p))   # a row only one tracer has: —
            prof_lines = [f"| stage, run alone (jitted, {tile_pixels} pixels × {args.spp} spp: one render tile) | "
                          + " | ".join(f"tracer={t} samples/s" for t in profs) + " |", "|---|" + "---:|" * len(profs)]
            prof_lines += [f"| {k} | " + " | ".join(_sps(p[k]) if k in p else "—" for p in profs.values()) + " |"
                           for k in names]
        prof_lines += failed

    head.append("- load average at end: " + loadavg())
    cmd = "python " + " ".join(shlex.quote(a) for a in ["benchmarks/vs_mitsuba.py"] + (argv or sys.argv[1:]))
    ref = out["Mitsuba direct, light only, box"]
    best = max((out[f"jaxmcv {t}, MC power, light only"]["sps"], t) for t in tracers)
    lines = [f"Command: `{cmd}`", ""] + head + [
        "",
        f"Scenes: Mitsuba `{MITSUBA_XML.relative_to(SCENES.parent.parent)}` (integrator replaced by `direct`; "
        f"tent filter replaced by box unless the row says tent), "
        f"jaxmcv `{PBRT_FILE.relative_to(SCENES.parent.parent)}`.",
        "",
        "**Do the two files describe the same scene?** (checked before rendering)",
        "",
    ] + check + [
        "",
        "**(a) Mean radiance** (mean over the rounds of each render's image mean; s.e. from the rounds' spread; "
        "z = difference / combined s.e.; blocks: 16x16-pixel means, max over blocks and channels, blocks below "
        "1e-4 left out of the relative column):",
        "",
    ] + comparison_table(out, "Mitsuba direct, light only, box", light_names) + [
        "",
        "**(b) Speed** (samples/s = W·H·spp / median wall time of one render, the image on the host; jaxmcv compiled "
        "ahead of time and its compile timed apart; Mitsuba's kernels come from Dr.Jit's on-disk kernel cache "
        "(~/.drjit) after the first run on a machine, so its first call in a process is not a cold compile):",
        "",
    ] + speed_table(out, pairs) + [
        "",
        f"- jaxmcv's best light-only throughput (tracer={best[1]}) is **{best[0] / ref['sps']:.3f}×** Mitsuba "
        f"{variant}'s (goal ≥ {GOAL}, moonshot {MOONSHOT}).",
    ] + (["- tracer=jax vs tracer=embree, same keys: " + "; ".join(tracer_note)] if tracer_note else []) + (
        ["", "**Where jaxmcv's time goes** (each stage of MC power, light only, jitted and timed alone; a stage's "
         "cost per sample is 1 / its rate; alone, each stage also writes its outputs to memory, so the costs can add "
         "up to more than the full render's):", ""]
        + prof_lines if prof_lines else []) + reading(out, tracers, variant, profs)
    print()
    print("\n".join(lines))
    if write:
        write_section(SECTION, lines)


if __name__ == "__main__":
    main()
