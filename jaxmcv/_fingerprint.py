"""What identifies a render, for its checkpoint: a digest of each part that can change the image.

A resume must continue only the same render. Naming the scene by its spec is not enough (a file
the loader read can be edited between a kill and a rerun), so the scene is identified by its
content: every array of the built `Scene` (geometry, BVH, materials, textures, lights, camera) and
its static sizes, which is everything a render reads of it. Whatever was edited (a pbrt file, an
included file, a PLY, an OBJ/MTL, a texture, ``--look-at`` or ``--fov``) reaches the render only
through those arrays, so an edit that changes the image changes the digest; one that does not
(a comment) leaves it, and the resume is then correct. The estimator is identified the same way
(its fields and every array it holds, e.g. MCV's cluster cache), so a traced parameter given as
an array counts by its value.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import jax
import numpy as np

# The parts of a render's identity, and how a refusal names them.
PART_NAMES = {
    "scene_content": "the scene's content (a file the loader read was edited, or the camera or resolution differ)",
    "scene": "the scene spec",
    "resolution": "the resolution",
    "seed": "the seed",
    "key": "the key",
    "tracer": "the tracer",
    "devices": "the device count",
    "estimator": "the estimator or its options",
    "spp": "the sample count",
    "seconds": "the time budget",
    "pass_spp": "the pass size",
    "x64": "float64 (JAX_ENABLE_X64)",
    "streams": "the sample streams (their number, or the version of the sampler that made them)",
}
# Bumped when a sampler's stream changes for the same estimator (2: RMC's and OptimalMIS's
# cross-fit halves as two streams with the stratified sampler), so an older checkpoint is refused.
STREAM_VERSION = 2


def _update_tree(h, tree) -> None:
    """Feed `tree`'s structure (static fields included) and every leaf's dtype, shape and bytes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h.update(str(treedef).encode())
    for leaf in leaves:
        if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(leaf).encode())


def tree_digest(tree) -> str:
    """A SHA-256 (hex, 16 digits) of a pytree's structure and values."""
    h = hashlib.sha256()
    _update_tree(h, tree)
    return h.hexdigest()[:16]


def scene_digest(scene) -> str:
    """The digest of what a render reads of `scene` (module doc): every field but `info` (its name,
    source and warnings, which do not change the image)."""
    h = hashlib.sha256()
    for f in dataclasses.fields(scene):
        if f.name != "info":
            h.update(f.name.encode())
            _update_tree(h, getattr(scene, f.name))
    return h.hexdigest()[:16]


def part_digests(parts: dict) -> dict[str, str]:
    """Each part's digest: a JSON value's own, hashed (so that a checkpoint holds no more of it)."""
    return {k: hashlib.sha256(json.dumps(v, sort_keys=True, default=str).encode()).hexdigest()[:16]
            for k, v in parts.items()}


def combined(digests: dict[str, str]) -> str:
    """One digest of all parts."""
    return hashlib.sha256(json.dumps(digests, sort_keys=True).encode()).hexdigest()[:16]


def differing(ours: dict[str, str], theirs) -> list[str]:
    """What differs between this render's part digests and a checkpoint's, in words (an old
    checkpoint without parts: nothing can be named)."""
    if not isinstance(theirs, dict):
        return []
    keys = [k for k in ours if ours[k] != theirs.get(k)] + [k for k in theirs if k not in ours]
    return [PART_NAMES.get(k, k) for k in keys]
