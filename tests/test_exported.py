"""Render programs kept as `jax.export` artefacts (jaxmcv._exported): a render through a kept
program is the render through the traced one, bit for bit; a program is kept only under its own
key; an unreadable entry is exported again; programs that cannot be exported (host callbacks) or
may not be (a traced-parameter guard) take the traced path.

Oracle: `Passes` with the export folder off (the traced programs, as before), same key."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import _exported
from jaxmcv.progressive import Passes

KEY = jax.random.key(5)


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=1", resolution=(6, 6))


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setattr(_exported, "folder", lambda: tmp_path)
    monkeypatch.setattr(_exported, "_unexportable", set())
    return tmp_path


def image(scene, est, spp=8):
    prog = Passes(scene, est, pass_spp=4)
    state = prog.init()
    seed = jaxmcv.sampling.stream_seed(KEY)
    for start in range(0, spp, 4):
        state = prog.step(state, seed, start, spp)
    rgb, var, stats = prog.finalize(state)
    return prog, [np.asarray(rgb), np.asarray(var)] + [np.asarray(stats[k]) for k in sorted(stats)]


def traced_image(scene, est, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(_exported, "folder", lambda: None)
        return image(scene, est)[1]


def kept(folder):
    return sorted(p.name.split("-")[0] for p in folder.glob("*.exp"))


@pytest.mark.parametrize("make", [lambda s: jaxmcv.MCV(sampler="independent").prepare(s), lambda s: jaxmcv.MC(light_sampler="tree", sampler="independent")],
                         ids=["MCV", "MC tree"])
def test_kept_programs_give_the_traced_image(scene, folder, monkeypatch, make):
    est = make(scene)
    want = traced_image(scene, est, monkeypatch)
    _, first = image(scene, est)                # exports and keeps init, pass and finalize
    assert kept(folder) == ["final", "init", "pass"]
    _, second = image(scene, est)               # loads them
    for a, b, c in zip(want, first, second):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_another_configuration_gets_its_own_entries(scene, folder):
    image(scene, jaxmcv.MCV(sampler="independent").prepare(scene))
    image(scene, jaxmcv.MCV(order=2, sampler="independent").prepare(scene))    # a static field: another treedef, another key
    assert kept(folder) == ["final", "final", "init", "init", "pass", "pass"]


def test_an_unreadable_entry_is_exported_again(scene, folder, monkeypatch):
    est = jaxmcv.MC(light_sampler="power", sampler="independent")
    want = traced_image(scene, est, monkeypatch)
    image(scene, est)
    for p in folder.glob("*.exp"):
        p.write_bytes(b"not an exported program")
    prog, got = image(scene, est)
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)
    assert all(len(p.read_bytes()) > 100 for p in folder.glob("*.exp"))


def test_callbacks_and_guards_take_the_traced_path(folder):
    pytest.importorskip("embreex")
    sc = jaxmcv.load_scene("cornell-box:lights=40,seed=1", resolution=(4, 4), tracer="embree")
    image(sc, jaxmcv.MC(light_sampler="power", sampler="independent"))          # the pass casts rays through host callbacks
    assert kept(folder) == ["final", "init"] and len(_exported._unexportable) == 1
    prog = _exported.prepare(jaxmcv.progressive._INIT, "guarded", (sc, jaxmcv.MC(sampler="independent")), dict(tile=4, guard=True,
                                                                                            devices=1))
    assert not prog.exported
