"""`load_scene(spec, **options)`: one entry point for files and built-ins."""

from __future__ import annotations

from pathlib import Path

from ..errors import SceneError
from ._build import build_scene
from ..model import Scene

MESH_SUFFIXES = (".obj", ".ply", ".gltf", ".glb")
SUFFIXES = (".pbrt",) + MESH_SUFFIXES
MESH_OPTIONS = ("camera", "fov", "resolution")  # the keywords of `load_mesh_file`


def _is_path(spec) -> bool:
    if isinstance(spec, Path):
        return True
    s = str(spec)
    return "/" in s or "\\" in s or s.lower().endswith(SUFFIXES)


def load_raw(spec, **options):
    """Parse a spec into a RawScene (no validation or device arrays yet).

    spec: a path to a .pbrt, .obj, .ply, .gltf or .glb file, or a built-in name with options,
    e.g. "cornell-box:lights=1494,seed=2". Keyword options go to the loader (built-in options;
    resolution=(W, H) for every spec; fov= and camera= for mesh files); an unknown one is a
    SceneError that lists those accepted.
    """
    if _is_path(spec):
        path = Path(spec)
        try:
            why = None if path.is_file() else "no such file" if not path.exists() else \
                "not a regular file (a folder, FIFO or device); expected a scene file"
        except (OSError, ValueError) as e:  # a name longer than the filesystem takes, a NUL byte
            why = f"cannot be read ({getattr(e, 'strerror', None) or e})"
        if why is not None:
            from ._raw import clip

            raise SceneError(clip(str(path), 200), why)
        suffix = path.suffix.lower()
        if suffix == ".pbrt":
            from ._pbrt import load_pbrt

            raw = load_pbrt(path, **options)
            if not (raw.meshes or raw.spheres or raw.disks):  # it could not be built
                raise SceneError(str(path), "the scene has no shapes; expected at least one Shape after WorldBegin")
            return raw
        if suffix in MESH_SUFFIXES:
            from ._trimesh import load_mesh_file

            if unknown := sorted(set(options) - set(MESH_OPTIONS)):
                raise SceneError(str(path), f"unknown option '{unknown[0]}'; a {suffix} file accepts "
                                            f"{', '.join(MESH_OPTIONS)}")
            return load_mesh_file(path, **options)
        raise SceneError(str(path), f"unsupported file type {suffix!r}; expected one of {', '.join(SUFFIXES)}")
    from ._builtins import load_builtin, parse_spec

    name, spec_options = parse_spec(str(spec))
    return load_builtin(name, **{**spec_options, **options})


def group_warnings(warnings) -> list[str]:
    """The loader's warnings with repeats folded: the same message at several places of a file (the
    "file:line: " prefix aside) is one line, naming how many more places there are."""
    groups: dict[str, list[str]] = {}
    for w in warnings:
        head, msg = _split_where(str(w))
        groups.setdefault(msg, []).append(head)
    out = []
    for msg, places in groups.items():
        first = f"{places[0]}: {msg}" if places[0] else msg
        out.append(first if len(places) == 1 else f"{first} (and {len(places) - 1} more places)")
    return out


def _split_where(w: str) -> tuple[str, str]:
    """("file:line", message) of a warning that starts with a file:line, else ("", w)."""
    head, sep, msg = w.partition(": ")
    if sep and head.rpartition(":")[2].isdigit():
        return head, msg
    return "", w


def load_scene(spec, *, camera=None, tracer: str = "jax", strict: bool = False, **options) -> Scene:
    """Load a scene file or built-in and build the device `Scene`.

    Args:
      spec: path or built-in spec (see `load_raw`); built-ins are "cornell-box" (lights=N),
        "veach-mis" and "lit-plane" (lights=N, seed=S).
      camera: override, a RawCamera or dict(eye=, target=, up=, fov=) (degrees, shorter axis) of
        finite numbers.
      tracer: "jax" (default) or "embree" (needs `pip install 'jaxmcv[embree]'`).
      resolution: (W, H) override, accepted for every spec; other options go to the loader (an
        unknown one is a SceneError listing those accepted).
      strict: every loader warning (something approximated, ignored or dropped: see the README's
        scene policy) is an error instead.
      emitter_sampling: "solid_angle" (default) or "area": how points on the area lights are
        sampled (`jaxmcv.lights._points`); a built-in spec may also say it
        ("cornell-box:lights=1494,emitter_sampling=area"), so the CLI can choose it.

    Raises SceneError (a ValueError) naming the file and line, or the option, on bad input.
    """
    resolution = options.get("resolution")
    if not _is_path(spec):   # a built-in's spec options may hold it too
        from ._builtins import parse_spec

        name, spec_options = parse_spec(str(spec))
        if "emitter_sampling" in spec_options:   # the loader's merge: keyword options win
            spec, options = name, {**spec_options, **options}
    emitter_sampling = options.pop("emitter_sampling", "solid_angle")
    raw = load_raw(spec, **options)
    scene = build_scene(raw, camera=camera, resolution=resolution, tracer=tracer, emitter_sampling=emitter_sampling)
    if strict and scene.info.warnings:
        where, msg = _split_where(scene.info.warnings[0])
        more = len(scene.info.warnings) - 1
        raise SceneError(where or str(spec), f"{msg} (strict: every loader warning is an error"
                                             + (f"; {more} more warnings" if more else "") + ")")
    return scene
