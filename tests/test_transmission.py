"""Diffuse transmission in a render, against Lambert's polygon formula.

A diffusetransmission plane (reflectance R, transmittance T) is seen from above. With the light
above, a pixel is R/π · L · E(x); with the light below, facing up, it is T/π · L · E(x), E the
irradiance of a unit-radiance polygon at x for the plane's lower normal. Every estimator shares the
integrand, and the light tree and MCV's cut rank receivers two-sided; MC (light tree, MIS), RMC
and MCV (light-cut clusters) are each checked. Tolerances as in test_render_mc: the aggregate z within
3, every pixel within 5 standard errors (fixed keys; 64 pixels, spp = 256).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv._rendering import render
from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at
from test_render_mc import assert_matches, footprint_points, polygon_irradiance

R, T, L = (0.3, 0.2, 0.1), (0.5, 0.4, 0.6), (5.0, 3.0, 1.0)
S, CENTRE = 0.5, np.array([0.3, 0.0, 0.1])


def _scene(below: bool):
    plane = RawMesh(np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], float),
                    np.array([[0, 2, 1], [0, 3, 2]]), 0, source="plane")
    y = -1.0 if below else 1.0
    quad = np.array([[-S, y, -S], [S, y, -S], [S, y, S], [-S, y, S]], float) + CENTRE
    faces = np.array([[0, 2, 1], [0, 3, 2]]) if below else np.array([[0, 1, 2], [0, 2, 3]])  # towards the plane
    light = RawMesh(quad, faces, 1, emission=L, source="emitter")
    mats = [RawMaterial("diffusetransmission", name="leaf", reflectance=R, transmittance=T),
            RawMaterial("diffuse", name="black", reflectance=(0, 0, 0))]
    cam = RawCamera(look_at((0, 0.5, 0), (0, 0, 0), (0, 0, 1)), 60.0, (8, 8))
    return build_scene(RawScene([plane, light], mats, cam, source="transmission-test")), quad


def _truth(scene, quad, albedo):
    x, shape = footprint_points(scene)
    n = np.sign(quad[0, 1]) * np.array([0.0, 1.0, 0.0])
    E = np.array([polygon_irradiance(p, n, quad) for p in x]).reshape(shape).mean(-1)
    return np.asarray(albedo) / math.pi * np.asarray(L) * E[..., None]


# MC with MIS covers light and BSDF sampling; MCV with per_light_max=1 takes the light-cut path.
ESTIMATORS = {"MC tree MIS": jaxmcv.MC(light_sampler="tree", mis="balance", sampler="independent"), "RMC": jaxmcv.RMC(sampler="independent"),
              "MCV cut": jaxmcv.MCV(per_light_max=1, sampler="independent")}


@pytest.mark.parametrize("below", [True, False], ids=["transmitted", "reflected"])
def test_diffuse_transmission_plane_matches_lambert(below):
    scene, quad = _scene(below)
    truth = _truth(scene, quad, T if below else R)
    # Reflection is every BSDF's path; transmission, new, takes each estimator.
    for i, (name, est) in enumerate(ESTIMATORS.items() if below else list(ESTIMATORS.items())[:1]):
        got = render(scene, est, spp=256, key=jax.random.key(20 + i))
        assert_matches(got, truth, f"{name}, light {'below' if below else 'above'}")


def test_scenes_without_transmission_carry_none():
    """A scene with no transmissive material compiles no transmission code (Materials.transmittance
    is None, and the BSDF switch has no such branch)."""
    scene = jaxmcv.load_scene("cornell-box", resolution=(4, 4))
    assert scene.materials.transmittance is None and not scene.materials.transmissive
    assert _scene(True)[0].materials.transmissive
