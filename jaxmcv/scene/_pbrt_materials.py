"""What surfaces look like in a pbrt-v4 scene (for `_pbrt`): spectra, textures, materials, lights.

`MaterialDirectives` holds the directives Texture, Material, MakeNamedMaterial, NamedMaterial,
AreaLightSource and LightSource, and the parameter readers behind them: RGB from "rgb",
"blackbody" and "spectrum" values (spectral emission normalised to luminance 1 as pbrt-v4 does;
pbrt's named metal spectra by their RGB fits), float and spectrum textures, roughness and eta.
It is a mixin of the loader in `_pbrt`, whose state and helpers (``state``, ``materials``,
``textures``, ``named_textures``, ``named_materials``, ``image_cache``; ``string_arg``, ``params``,
``need_world``, ``resolve``, ``warn``, ``unused``, ``warn_ignored``) it uses.
"""

from __future__ import annotations

import functools
import math
import re

import numpy as np

from jaxmcv.colour import LUMINANCE
from jaxmcv.errors import SceneError
from jaxmcv.lights._infinite import square_to_sphere
from jaxmcv.scene._pbrt_files import file_problem, read_image, substitute_image
from jaxmcv.scene._pbrt_lexer import Params
from jaxmcv.scene._raw import COORD_MAX, COORD_RULE, F32_MAX, RawLight, RawMaterial, RawTexture, clip

MATERIALS = ("diffuse", "conductor", "coateddiffuse", "dielectric", "thindielectric", "diffusetransmission",
             "interface")
INTERFACE = -2  # material index of pbrt's invisible "interface" material

# RGB fits of pbrt-v4's named metal spectra (sRGB primaries), the values Tungsten/Mitsuba use.
_METALS = {
    "Cu": ((0.200438, 0.924033, 1.102212), (3.912949, 2.452848, 2.142188)),
    "Au": ((0.143119, 0.374957, 1.442479), (3.983160, 2.385721, 1.603215)),
    "Ag": ((0.155265, 0.116723, 0.138342), (4.828350, 3.122250, 2.146960)),
    "Al": ((1.657460, 0.880369, 0.521229), (9.223869, 6.269523, 4.837001)),
}

def upper_illuminance(img: np.ndarray, sub: int = 0) -> float:
    """∫ Y(L(ω)) max(cos θ, 0) dω over an equal-area square image (R, R, 3) (θ from the light's
    +z), by sub x sub points per texel (default: 4, 1 from R = 256 on), each of solid angle
    4π / (R sub)²."""
    R = img.shape[0]
    sub = sub or (4 if R < 256 else 1)
    g = (np.arange(R * sub) + 0.5) / (R * sub)
    x, y = np.meshgrid(g, g)
    z = np.asarray(square_to_sphere(x.ravel(), y.ravel()))[2].reshape(R * sub, R * sub)
    Y = img @ np.asarray(LUMINANCE)
    Yt = np.repeat(np.repeat(Y, sub, 0), sub, 1)
    return float(np.sum(Yt * np.maximum(z, 0)) * 4 * math.pi / (R * sub) ** 2)


# ============================================================================================
# Colour: spectra the subset can turn into RGB
# ============================================================================================


def _cmf(lam):
    """CIE 1931 colour matching functions, the multi-lobe Gaussian fit of Wyman et al. (2013)."""
    def g(mu, s1, s2):
        s = np.where(lam < mu, s1, s2)
        return np.exp(-0.5 * ((lam - mu) / s) ** 2)
    x = 1.056 * g(599.8, 37.9, 31.0) + 0.362 * g(442.0, 16.0, 26.7) - 0.065 * g(501.1, 20.4, 26.2)
    y = 0.821 * g(568.8, 46.9, 40.5) + 0.286 * g(530.9, 16.3, 31.1)
    z = 1.217 * g(437.0, 11.8, 36.0) + 0.681 * g(459.0, 26.0, 13.8)
    return x, y, z


_LAMBDA = np.linspace(360.0, 830.0, 471)  # nm, the grid spectra are integrated on
_XYZ_TO_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                         [-0.9692660, 1.8760108, 0.0415560],
                         [0.0556434, -0.2040259, 1.0572252]])


def _emission_rgb(lam, s):
    """Linear sRGB of an emission spectrum normalised to luminance 1, as pbrt-v4 scales area
    lights (``scale /= SpectrumToPhotometric(L)``), so that ``scale`` sets the luminance."""
    xyz = np.array([np.trapezoid(c * s, lam) for c in _cmf(lam)])
    if not xyz[1] > 0:
        return None
    return tuple(float(v) for v in np.maximum(_XYZ_TO_SRGB @ (xyz / xyz[1]), 0.0))


def _blackbody_rgb(T):
    """Linear sRGB of a blackbody of T kelvin (luminance 1), or None when it has no visible light
    (T so low that its spectrum underflows)."""
    lam = _LAMBDA
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        s = 1.0 / (lam ** 5 * np.expm1(1.4387769e7 / (lam * T)))
    return _emission_rgb(lam, s) if np.all(np.isfinite(s)) else None


# ============================================================================================
# The directives
# ============================================================================================


class MaterialDirectives:
    """The loader's appearance directives (a mixin of `_pbrt._Loader`)."""

    # -- lights ----------------------------------------------------------------------------

    def d_LightSource(self, lex, tok, where):
        """infinite, distant, point and spot lights (`RawLight`); goniometric and projection are
        dropped with a warning."""
        kind = self.string_arg(lex, tok, "a quoted light type")
        owner = f'LightSource "{kind}"'
        ps = self.params(lex, owner, "light")
        self.need_world("LightSource", where)
        if kind not in ("infinite", "distant", "point", "spot"):
            self.warn(where, f"{owner} is not supported and is dropped (jaxmcv renders infinite, "
                             "distant, point, spot and area lights)")
            return
        ctm = self.state.ctm
        scale = ps.one("scale", "float", 1.0)
        if not (math.isfinite(scale) and scale >= 0):
            raise SceneError(ps.at("scale"), f"{owner}: scale {scale}; expected a non-negative number")
        point = lambda name, d: (ctm @ np.append(np.asarray(ps.array(name, "point3", 3)[0] if ps.has(name)  # noqa: E731
                                                            else d, float), 1.0))[:3]
        if kind == "infinite":
            light = self.infinite_light(ps, owner, where, ctm, scale)
        else:
            key = "L" if kind == "distant" else "I"
            rgb = np.asarray(self.spectrum(ps, key, (1.0, 1.0, 1.0), "illuminant"), float) * scale
            if kind == "distant":
                frm, to = point("from", (0, 0, 0)), point("to", (0, 0, 1))
                if (E := ps.one("illuminance", "float", -1.0)) > 0:
                    rgb = rgb * E
                light = RawLight("distant", L=tuple(rgb), w=tuple(frm - to))
            else:
                frm = point("from", (0, 0, 0))
                cos_s = cos_e = 1.0
                w = (0.0, 0.0, 1.0)
                if not np.all(np.abs(frm) <= COORD_MAX):
                    raise SceneError(ps.at("from") or where, f'{owner}: "from" becomes {frm.tolist()} under the '
                                                             f"current transform; {COORD_RULE}")
                if kind == "spot":
                    to = point("to", (0, 0, 1))
                    w = tuple(to - frm)
                    cone, delta = ps.one("coneangle", "float", 30.0), ps.one("conedelta", "float", 5.0)
                    cos_e, cos_s = math.cos(math.radians(cone)), math.cos(math.radians(cone - delta))
                if (phi := ps.one("power", "float", -1.0)) > 0:  # pbrt-v4: I from the total power
                    k_e = 4 * math.pi if kind == "point" else 2 * math.pi * ((1 - cos_s) + (cos_s - cos_e) / 2)
                    rgb = rgb * phi / k_e
                light = RawLight(kind, L=tuple(rgb), p=tuple(frm), w=w, cos_start=cos_s, cos_end=cos_e)
            if not np.linalg.norm(np.asarray(light.w)) > 0:
                raise SceneError(where, f'{owner}: "from" and "to" coincide; expected a direction')
        self.unused(ps)
        light.source = where
        self.lights.append(light)

    def infinite_light(self, ps: Params, owner, where, ctm, scale):
        """A constant ("L") or image ("filename", pbrt-v4's equal-area square) infinite light;
        "illuminance" rescales it to that illuminance on a surface facing the light's +z."""
        fname = ps.one("filename", "string", None)
        if ps.has("portal"):
            self.warn(ps.at("portal"), f'{owner}: "portal" is ignored (the light is sampled whole)')
            ps.ignore("portal")
        if fname is not None:
            if ps.has("L"):
                raise SceneError(ps.at("L"), f'{owner}: give "L" or "filename", not both')
            full, shown = self.resolve(fname, ps.at("filename"), "image file")
            if (why := file_problem(full)) is not None:
                raise SceneError(ps.at("filename"), f"{owner}: image file {clip(shown, 200)} {why}")
            img = read_image(full, "sRGB", ps.at("filename")).astype(np.float64)
            if img.shape[0] != img.shape[1]:
                raise SceneError(ps.at("filename"), f"{owner}: image {shown} is {img.shape[1]}x{img.shape[0]}; "
                                                    "expected a square image (pbrt-v4's equal-area mapping)")
        else:
            img = np.asarray(self.spectrum(ps, "L", (1.0, 1.0, 1.0), "illuminant"), float).reshape(1, 1, 3)
        img = img * scale
        if (E := ps.one("illuminance", "float", -1.0)) > 0:
            have = upper_illuminance(img)
            if have > 0:
                img = img * (E / have)
        u, _, vt = np.linalg.svd(ctm[:3, :3])
        return RawLight("infinite", image=img, to_world=u @ vt)

    def d_AreaLightSource(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted area light type")
        ps = self.params(lex, f'AreaLightSource "{kind}"', "light")
        self.need_world("AreaLightSource", where)
        if kind != "diffuse":
            raise SceneError(where, f'AreaLightSource "{kind}" is not supported; expected '
                                    '"diffuse"')
        L = self.spectrum(ps, "L", (1.0, 1.0, 1.0), "illuminant")
        scale = ps.one("scale", "float", 1.0)
        two_sided = bool(ps.one("twosided", "bool", False))
        for n in ("filename", "power", "alpha"):
            if ps.has(n) and not (n == "alpha" and ps.one("alpha", "float", 1.0) == 1.0):
                raise SceneError(ps.at(n), f'AreaLightSource: "{n}" is not supported; '
                                           'expected "L" and "scale"')
        self.unused(ps)
        if not (math.isfinite(scale) and scale >= 0):
            raise SceneError(ps.at("scale"), f"AreaLightSource: scale {scale}; expected a "
                                             "non-negative number")
        self.state.area_light = (tuple(float(c) * scale for c in L), two_sided, where)

    def spectrum(self, ps: Params, name, default, kind):
        """An RGB from an "rgb", "blackbody" or "spectrum" parameter; "texture" gives its name."""
        types = ("rgb", "spectrum", "blackbody") + (("texture",) if kind == "albedo" else ())
        p = ps.find(name, types)
        if p is None:
            return default
        owner = f"{ps.owner}: parameter {p.decl}"
        if p.type == "texture":
            if len(p.values) != 1:
                raise SceneError(p.where, f"{owner} takes 1 texture name")
            return ("texture", p.values[0], p.where)
        if p.type == "rgb":
            if len(p.values) != 3:
                raise SceneError(p.where, f"{owner} takes 3 values; got {len(p.values)}")
            rgb = tuple(float(v) for v in p.values)
        elif p.type == "blackbody":
            if kind != "illuminant" or len(p.values) != 1 or not 0 < p.values[0] < math.inf:
                raise SceneError(p.where, f"{owner}: expected one finite temperature in kelvin, for an "
                                          "emission")
            rgb = _blackbody_rgb(float(p.values[0]))
            if rgb is None:
                raise SceneError(p.where, f"{owner}: a blackbody of {float(p.values[0]):g} K emits no visible "
                                          "light; expected a higher temperature (e.g. 1000 to 20000)")
        elif isinstance(p.values, list):  # a named spectrum (or a file)
            rgb = self.named_spectrum(p, owner, kind)
        else:
            v = np.asarray(p.values)
            if v.size < 4 or v.size % 2 or not np.all(np.isfinite(v)) or np.any(np.diff(v[0::2]) <= 0):
                raise SceneError(p.where, f"{owner}: expected finite (wavelength nm, value) pairs with "
                                          "increasing wavelengths")
            if kind == "illuminant":  # pbrt-v4 normalises spectral emission to luminance 1
                lam = _LAMBDA
                rgb = _emission_rgb(lam, np.interp(lam, v[0::2], v[1::2], left=0, right=0))
                if rgb is None:
                    raise SceneError(p.where, f"{owner}: the spectrum has no visible energy")
            elif np.all(v[1::2] == v[1]):
                rgb = (float(v[1]),) * 3
            else:
                raise SceneError(p.where, f"{owner}: spectral curves are supported for emission "
                                          "only; expected rgb values")
        lo = 1e-12 if kind in ("ior", "glass") else 0.0
        if not all(math.isfinite(c) and c >= lo for c in rgb) or (
                kind == "albedo" and max(rgb) > 1):
            want = "in [0, 1]" if kind == "albedo" else "positive" if lo > 0 else \
                "non-negative"
            raise SceneError(p.where, f"{owner} = {tuple(round(c, 6) for c in rgb)}; expected "
                                      f"values {want}")
        return rgb

    def named_spectrum(self, p, owner, kind):
        if len(p.values) != 1:
            raise SceneError(p.where, f"{owner} takes 1 name")
        n = p.values[0]
        m = re.fullmatch(r"metal-(\w+)-(eta|k)", n)
        if m and m.group(1) in _METALS and kind in ("ior", "extinction"):
            self.warn(p.where, f'{owner} "{n}" is approximated by its RGB fit')
            return _METALS[m.group(1)][0 if m.group(2) == "eta" else 1]
        if n == "stdillum-D65" and kind == "illuminant":
            return (1.0, 1.0, 1.0)
        if n == "stdillum-A" and kind == "illuminant":
            return _blackbody_rgb(2856.0)
        if n.startswith("glass-") and kind == "glass":
            self.warn(p.where, f'{owner} "{n}" is read as eta 1.5 (dielectrics add no direct '
                               "light)")
            return (1.5, 1.5, 1.5)
        known = ", ".join(f"metal-{k}-eta/k" for k in _METALS) if kind in ("ior", "extinction") else \
            "stdillum-D65, stdillum-A" if kind == "illuminant" else "none"
        raise SceneError(p.where, f'{owner}: named spectrum or spectrum file "{n}" is not '
                                  f"supported; expected rgb values (named spectra known here: "
                                  f"{known})")

    # -- textures and materials ------------------------------------------------------------

    def d_Texture(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted texture name")
        ttype = self.string_arg(lex, tok, 'a quoted texture type ("spectrum" or "float")')
        tclass = self.string_arg(lex, tok, 'a quoted texture class ("imagemap", "constant")')
        owner = f'Texture "{name}" "{ttype}" "{tclass}"'
        ps = self.params(lex, owner, "texture")
        self.need_world("Texture", where)
        if ttype not in ("spectrum", "float", "color"):
            raise SceneError(where, f'{owner}: type "{ttype}" is unknown; expected "spectrum" or '
                                    '"float"')
        spectral = ttype != "float"
        if name in self.named_textures:
            self.warn(where, f'{owner} redefines texture "{name}"')
        if tclass == "constant":
            value = self.spectrum(ps, "value", (1.0,) * 3, "texture") if spectral else \
                ps.one("value", "float", 1.0)
            self.unused(ps)
            self.named_textures[name] = ("constant", spectral, value, where)
            return
        if tclass in ("checkerboard", "scale", "mix"):
            self.named_textures[name] = getattr(self, "texture_" + tclass)(ps, owner, spectral) + (where,)
            self.unused(ps)
            return
        if tclass != "imagemap":
            raise SceneError(where, f'{owner}: class "{tclass}" is not supported; expected '
                                    "imagemap, checkerboard, scale, mix or constant")
        fname = ps.one("filename", "string", None)
        if not fname:
            raise SceneError(where, f'{owner}: needs "string filename"')
        uvmap = self.uv_mapping(ps, owner)
        wrap = ps.one("wrap", "string", "repeat")
        if wrap != "repeat":
            self.warn(ps.at("wrap"), f'{owner}: wrap "{wrap}" is ignored (textures repeat)')
        scale, invert = ps.one("scale", "float", 1.0), bool(ps.one("invert", "bool", False))
        if not abs(scale) <= F32_MAX:
            raise SceneError(ps.at("scale"), f"{owner}: scale {scale:g} is beyond float32's range (3.4e38); "
                                             "expected a smaller factor")
        full, shown = self.resolve(fname, ps.at("filename"), "texture file")
        if (why := file_problem(full)) is not None:
            alt = substitute_image(full, shown) if why == "not found" else None
            if alt is None:
                raise SceneError(ps.at("filename"), f"{owner}: image file {clip(shown, 200)} {why}")
            self.warn(ps.at("filename"), f"{owner}: {shown} not found; using {alt[1]} instead")
            full, shown = alt
        # pbrt-v4 decodes 8-bit files as sRGB; "encoding" applies to PNG files only.
        png = full.suffix.lower() == ".png"
        encoding = ps.one("encoding", "string", "sRGB") if png else "sRGB"
        ps.ignore("filter", "maxanisotropy", "encoding")
        self.unused(ps)
        fwhere = ps.at("filename")
        if not spectral:  # a float image (roughness map, alpha mask): its pixels load when an alpha reads it
            self.named_textures[name] = ("image", False, lambda: (self.image_index(full, encoding, scale, invert,
                                                                                    fwhere, True), uvmap), where)
            return
        self.named_textures[name] = ("image", True, (self.image_index(full, encoding, scale, invert, fwhere),
                                                     uvmap), where)

    def image_index(self, full, encoding, scale, invert, where, float_=False):
        """Index in ``textures`` of an image file's texture, read once: linear RGB, or for a float
        texture its channel 0 in all three (pbrt-v4's float image textures read channel 0)."""
        key = (full, encoding, scale, invert, float_)
        if key not in self.image_cache:
            img = read_image(full, encoding, where)
            if float_:
                img = np.repeat(img[:, :, :1], 3, axis=2)
            with np.errstate(over="ignore", invalid="ignore"):
                img = img * np.float32(scale)
            if not np.all(np.isfinite(img)):
                raise SceneError(where, f"image {full.name}: its texels times scale {scale:g} are not finite in "
                                        "float32 (beyond 3.4e38, or NaN in the file); expected finite texels")
            if invert:
                img = np.maximum(1.0 - img, 0.0).astype(np.float32)
            self.textures.append(RawTexture(image=img, source=str(full)))
            self.image_cache[key] = len(self.textures) - 1
        return self.image_cache[key]

    def uv_mapping(self, ps: Params, owner):
        """(uscale, vscale, udelta, vdelta) of a texture's "uv" mapping (the only one supported)."""
        mapping = ps.one("mapping", "string", "uv")
        if mapping != "uv":
            raise SceneError(ps.at("mapping"), f'{owner}: mapping "{mapping}" is not '
                                               'supported; expected "uv"')
        return tuple(ps.one(n, "float", d) for n, d in
                     (("uscale", 1.0), ("vscale", 1.0), ("udelta", 0.0), ("vdelta", 0.0)))

    def texture_operand(self, ps: Params, name, default, spectral):
        """A texture's input: ("constant", rgb or float) or ("image", (index, uvmap)), from a value
        or a named texture. Float inputs must be constant (float images are read by alpha only)."""
        p = ps.find(name, (("rgb", "spectrum", "blackbody") if spectral else ("float",)) + ("texture",))
        if p is None:
            return ("constant", default)
        if p.type == "texture":
            kind, _, value, _ = self.texture_ref(("texture", p.values[0], p.where), spectral)
            if kind == "image" and not spectral:
                raise SceneError(p.where, f'{ps.owner}: "{name}" names a float image texture; '
                                          "expected a float or a constant texture")
            return (kind, value)
        return ("constant", self.spectrum(ps, name, default, "texture") if spectral else
                ps.one(name, "float", default))

    def derived_image(self, images, fn, owner, where):
        """("image", (index, uvmap)) of a new texture fn(*operands): each operand an RGB triple or
        a float (constants), or an (index, uvmap) of an image texture. The image operands must all
        be one texture, since only one uv mapping reaches a shape."""
        refs = {v for k, v in images if k == "image"}
        if len(refs) > 1:
            raise SceneError(where, f"{owner}: combines two different image textures; expected at "
                                    "most one image (the others constant)")
        (index, uvmap), = refs
        src = self.textures[index]
        args = [np.asarray(src.image) if k == "image" else np.broadcast_to(np.asarray(v, np.float32), (3,))
                for k, v in images]
        img = np.maximum(np.asarray(fn(*args), np.float32), 0.0)
        self.textures.append(RawTexture(image=img, source=owner, nearest=src.nearest))
        return ("image", True, (len(self.textures) - 1, uvmap))

    def texture_checkerboard(self, ps: Params, owner, spectral):
        """pbrt-v4's 2-D checkerboard: tex1 where ⌊s⌋ + ⌊t⌋ is even, tex2 where it is odd, at
        (s, t) = (uscale u + udelta, vscale v + vdelta). Stored as a 2 x 2 nearest texture over
        half that frequency, so it is exact (no filtering), as pbrt-v4 evaluates it unfiltered."""
        dim = ps.one("dimension", "integer", 2)
        if dim != 2:
            raise SceneError(ps.at("dimension"), f"{owner}: dimension {dim} is not supported; "
                                                 "expected 2")
        su, sv, du, dv = self.uv_mapping(ps, owner)
        ps.ignore("filter")
        one, zero = ((1.0,) * 3, (0.0,) * 3) if spectral else (1.0, 0.0)
        t1, t2 = (self.texture_operand(ps, n, d, spectral) for n, d in (("tex1", one), ("tex2", zero)))
        if t1[0] != "constant" or t2[0] != "constant":
            raise SceneError(ps.at("tex1") if t1[0] != "constant" else ps.at("tex2"),
                             f"{owner}: textured tex1/tex2 are not supported; expected constants")
        uvmap = (su / 2, sv / 2, du / 2, dv / 2)
        a, b = (np.broadcast_to(np.asarray(t[1], np.float32), (3,)) for t in (t1, t2))

        @functools.cache
        def index():  # once, however many shapes read it
            # Row 0 is v' in [1/2, 1) (the image top): cell ⌊t⌋ odd; column 0 is ⌊s⌋ even.
            self.textures.append(RawTexture(image=np.stack([np.stack([b, a]), np.stack([a, b])]),
                                            source=owner, nearest=True))
            return len(self.textures) - 1

        if not spectral:  # a float checkerboard: its texture is made when an alpha reads it
            return ("image", False, lambda: (index(), uvmap))
        return ("image", True, (index(), uvmap))

    def texture_scale(self, ps: Params, owner, spectral):
        """pbrt-v4's "scale": tex · scale."""
        one = (1.0,) * 3 if spectral else 1.0
        tex = self.texture_operand(ps, "tex", one, spectral)
        scale = self.texture_operand(ps, "scale", 1.0, False)
        if tex[0] == "constant":
            return ("constant", spectral, tuple(np.asarray(tex[1]) * scale[1]) if spectral else tex[1] * scale[1])
        if not spectral:
            return ("image", False, None)
        return self.derived_image([tex, scale], lambda t, c: t * c[..., :1], owner, ps.at("tex"))

    def texture_mix(self, ps: Params, owner, spectral):
        """pbrt-v4's "mix": (1 − amount) · tex1 + amount · tex2."""
        one, zero = ((1.0,) * 3, (0.0,) * 3) if spectral else (1.0, 0.0)
        t1, t2 = (self.texture_operand(ps, n, d, spectral) for n, d in (("tex1", zero), ("tex2", one)))
        amount = self.texture_operand(ps, "amount", 0.5, False)
        if t1[0] == "constant" and t2[0] == "constant":
            a = amount[1]
            value = tuple((1 - a) * np.asarray(t1[1]) + a * np.asarray(t2[1])) if spectral else \
                (1 - a) * t1[1] + a * t2[1]
            return ("constant", spectral, value)
        if not spectral:
            return ("image", False, None)
        return self.derived_image([t1, t2, amount], lambda x, y, a: (1 - a[..., :1]) * x + a[..., :1] * y,
                                  owner, ps.at("tex1") or ps.at("tex2"))

    def texture_ref(self, ref, spectral):
        _, tname, where = ref
        t = self.named_textures.get(tname)
        if t is None:
            raise SceneError(where, f'texture "{tname}" is not defined; define it with Texture '
                                    "before use")
        if t[1] != spectral:
            raise SceneError(where, f'texture "{tname}" is a {"spectrum" if t[1] else "float"} '
                                    f'texture; expected a {"spectrum" if spectral else "float"} '
                                    "texture")
        return t

    def float_param(self, ps: Params, name, default):
        """A float parameter that may also name a constant float texture."""
        p = ps.find(name, ("float", "texture"))
        if p is None:
            return default
        if p.type == "float":
            return ps.one(name, "float", default)
        kind, _, value, _ = self.texture_ref(("texture", p.values[0], p.where), spectral=False)
        if kind != "constant":
            raise SceneError(p.where, f'{ps.owner}: a textured "{name}" is not supported; '
                                      "expected a float or a constant texture")
        return value

    def alpha_param(self, ps: Params):
        """A shape's "alpha" (pbrt-v4): (constant, texture index or -1, the texture's uv mapping or
        None). A "float alpha" or a constant float texture must lie in [0, 1]; a "texture alpha"
        names a float imagemap (its channel 0) or checkerboard of constants. 1 means opaque."""
        p = ps.find("alpha", ("float", "texture"))
        if p is None:
            return 1.0, -1, None
        if p.type == "float":
            a, what = ps.one("alpha", "float", 1.0), '"float alpha"'
        else:
            if len(p.values) != 1:
                raise SceneError(p.where, f"{ps.owner}: parameter {p.decl} takes 1 texture name")
            kind, _, value, _ = self.texture_ref(("texture", p.values[0], p.where), spectral=False)
            if kind == "image":
                if value is None:
                    raise SceneError(p.where, f'{ps.owner}: alpha texture "{p.values[0]}" is not supported; '
                                              "expected a float imagemap, checkerboard or constant")
                index, uvmap = value()
                return 1.0, index, uvmap
            a, what = value, f'alpha texture "{p.values[0]}"'
        if not 0 <= a <= 1:
            raise SceneError(p.where, f"{ps.owner}: {what} is {a}; expected a value in [0, 1]")
        return float(a), -1, None

    def roughness(self, ps: Params):
        r = self.float_param(ps, "roughness", 0.0)
        u, v = self.float_param(ps, "uroughness", r), self.float_param(ps, "vroughness", r)
        if not (u >= 0 and v >= 0):
            raise SceneError(ps.at("uroughness") or ps.at("roughness"),
                             f"{ps.owner}: roughness ({u}, {v}); expected non-negative values")
        if ps.one("remaproughness", "bool", True):  # TrowbridgeReitz RoughnessToAlpha: sqrt
            u, v = math.sqrt(u), math.sqrt(v)
        return (float(u), float(v))

    def reflectance(self, ps: Params, name="reflectance", default=(0.5, 0.5, 0.5)):
        """(rgb, texture index, uv mapping) of a material's "reflectance" (or another albedo)."""
        r = self.spectrum(ps, name, default, "albedo")
        if r[0] != "texture":
            return r, -1, None
        kind, _, value, _ = self.texture_ref(r, spectral=True)
        if kind == "constant":
            if not all(0 <= c <= 1 for c in value):
                raise SceneError(r[2], f"{ps.owner}: {name} texture value {value}; "
                                       "expected values in [0, 1]")
            return tuple(value), -1, None
        index, uvmap = value
        return (1.0, 1.0, 1.0), index, uvmap

    def make_material(self, mtype, ps: Params, where, name=""):
        """A material directive → (index into materials or INTERFACE, uv mapping or None)."""
        # Bump and normal maps perturb the shading normal only (not the geometry nor what shadows):
        # ignored, the surface shaded with its interpolated normal (README, scene policy).
        self.warn_ignored(ps, ("displacement", "normalmap"), ps.owner,
                          "bump and normal maps are not modelled; the surface is shaded with its unperturbed normal")
        uvmap, mat = None, None
        if mtype == "diffusetransmission":
            rgb, tex, uvmap = self.reflectance(ps, "reflectance", (0.25,) * 3)
            trgb, ttex, tuvmap = self.reflectance(ps, "transmittance", (0.25,) * 3)
            if uvmap is not None and tuvmap is not None and uvmap != tuvmap:
                raise SceneError(ps.at("transmittance"), f"{ps.owner}: the reflectance and "
                                 "transmittance textures have different uv mappings; expected one")
            scale = self.float_param(ps, "scale", 1.0)
            if not (math.isfinite(scale) and scale >= 0):
                raise SceneError(ps.at("scale"), f"{ps.owner}: scale {scale}; expected a "
                                                 "non-negative number")
            mat = RawMaterial("diffusetransmission", name, reflectance=rgb, reflectance_texture=tex,
                              transmittance=trgb, transmittance_texture=ttex, scale=float(scale))
            uvmap = uvmap or tuvmap
        if mtype == "interface":
            self.unused(ps)
            return INTERFACE, None
        if mtype == "diffuse":
            rgb, tex, uvmap = self.reflectance(ps)
            mat = RawMaterial("diffuse", name, reflectance=rgb, reflectance_texture=tex)
        elif mat is not None:
            pass
        elif mtype == "conductor":
            alpha = self.roughness(ps)
            if ps.has("reflectance"):  # pbrt-v4's artist mode: eta = 1, k from the reflectance
                r = self.spectrum(ps, "reflectance", None, "albedo")
                if r[0] == "texture":
                    raise SceneError(r[2], f"{ps.owner}: a textured reflectance is not supported "
                                           "on conductors")
                r = np.minimum(np.asarray(r), 0.9999)
                eta, k = (1.0, 1.0, 1.0), tuple(float(c) for c in 2 * np.sqrt(r) / np.sqrt(1 - r))
                ps.ignore("eta", "k")
            else:
                eta = self.spectrum(ps, "eta", None, "ior")
                k = self.spectrum(ps, "k", None, "extinction")  # k = 0 is a dielectric-like metal
                if eta is None or k is None:
                    self.warn(where, f"{ps.owner}: eta/k default to pbrt's copper (metal-Cu), "
                                     "approximated by its RGB fit")
                eta, k = eta or _METALS["Cu"][0], k or _METALS["Cu"][1]
            mat = RawMaterial("conductor", name, alpha=alpha, eta=eta, k=k)
        elif mtype == "coateddiffuse":
            rgb, tex, uvmap = self.reflectance(ps)
            alpha = self.roughness(ps)
            eta = self.eta(ps, "coateddiffuse")
            self.warn_ignored(ps, ("thickness", "albedo", "g", "maxdepth", "nsamples"), ps.owner,
                              "jaxmcv's coated diffuse model has a thin, clear coat")
            mat = RawMaterial("coateddiffuse", name, reflectance=rgb, reflectance_texture=tex,
                              alpha=alpha, eta=(eta,) * 3)
        elif mtype in ("dielectric", "thindielectric"):
            eta = self.eta(ps, "glass")
            ps.ignore("roughness", "uroughness", "vroughness", "remaproughness")
            if mtype == "thindielectric":
                self.warn(where, f"{ps.owner}: read as a dielectric (it adds no direct light "
                                 "either way)")
            mat = RawMaterial("dielectric", name, eta=(eta,) * 3)
        else:
            raise SceneError(where, f'material type "{mtype}" is not supported; expected one of '
                                    f"{', '.join(MATERIALS)}")
        self.unused(ps)
        mat.source = where
        self.materials.append(mat)
        return len(self.materials) - 1, uvmap

    def eta(self, ps: Params, kind):
        p = ps.find("eta", ("float", "spectrum"))
        if p is None:
            return 1.5
        if p.type == "float":
            e = ps.one("eta", "float", 1.5)
        else:
            e = self.spectrum(ps, "eta", (1.5,) * 3, "glass" if kind == "glass" else "ior")[0]
        if not e > 0:
            raise SceneError(p.where, f"{ps.owner}: eta {e}; expected a positive number")
        return float(e)

    def d_Material(self, lex, tok, where):
        mtype = self.string_arg(lex, tok, "a quoted material type")
        ps = self.params(lex, f'Material "{mtype}"', "material")
        self.need_world("Material", where)
        self.state.material = self.make_material(mtype, ps, where) if mtype else (INTERFACE, None)

    def d_MakeNamedMaterial(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted material name")
        ps = self.params(lex, f'MakeNamedMaterial "{name}"', "material")
        self.need_world("MakeNamedMaterial", where)
        if name in self.named_materials:
            raise SceneError(where, f'MakeNamedMaterial: "{name}" is already defined at '
                                    f"{self.named_materials[name][2]}")
        mtype = ps.one("type", "string", None)
        if mtype is None:
            raise SceneError(where, f'MakeNamedMaterial "{name}": needs "string type" (one of '
                                    f"{', '.join(MATERIALS)})")
        index, uvmap = self.make_material(mtype, ps, where, name)
        self.named_materials[name] = (index, uvmap, where)

    def d_NamedMaterial(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted material name")
        self.need_world("NamedMaterial", where)
        if name not in self.named_materials:
            raise SceneError(where, f'NamedMaterial: "{name}" is not defined; expected one of '
                                    f"{', '.join(sorted(self.named_materials)) or 'none'}")
        self.state.material = self.named_materials[name][:2]

