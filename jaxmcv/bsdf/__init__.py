"""BSDFs for direct illumination: Lambertian diffuse, GGX rough conductor, coated diffuse.

Per shading point, in the local frame (z = shading normal, directions pointing away from the
surface): ``f(params, wo, wi)``, ``pdf(params, wo, wi)``, ``sample(params, wo, u) -> (wi, pdf, f)``.
``frame(n)``, ``to_local``, ``to_world`` move directions in and out of that frame. The per-lobe
kernels (``diffuse_*``, ``conductor_*``, ``coated_*``), the microfacet pieces (``ggx_*``,
``smith_*``) and the Fresnel terms are exported for tests and for callers that know the kind.
"""

from ._coated import coated_f, coated_pdf, coated_sample, coated_spec_weight
from ._conductor import conductor_f, conductor_pdf, conductor_sample
from ._diffuse import cosine_hemisphere, diffuse_f, diffuse_pdf, diffuse_sample
from ._dispatch import BSDFParams, f, params_from_table, pdf, sample
from ._frame import frame, to_local, to_world
from ._fresnel import (fresnel_conductor, fresnel_dielectric, fresnel_hemispherical,
                       fresnel_hemispherical_internal)
from ._microfacet import (ALPHA_MIN, ALPHA_SMOOTH, ggx_D, ggx_reflection_pdf, ggx_reflection_sample,
                          ggx_sample_vndf, ggx_visibility, ggx_vndf_pdf, half_vector, is_smooth, smith_G1,
                          smith_G2, smith_lambda)

__all__ = [
    "ALPHA_MIN", "ALPHA_SMOOTH", "BSDFParams", "coated_f", "coated_pdf", "coated_sample", "coated_spec_weight",
    "conductor_f", "conductor_pdf", "conductor_sample", "cosine_hemisphere", "diffuse_f", "diffuse_pdf",
    "diffuse_sample", "f", "frame", "fresnel_conductor", "fresnel_dielectric", "fresnel_hemispherical",
    "fresnel_hemispherical_internal", "ggx_D", "ggx_reflection_pdf", "ggx_reflection_sample", "ggx_sample_vndf",
    "ggx_visibility", "ggx_vndf_pdf", "half_vector", "is_smooth", "params_from_table", "pdf", "sample",
    "smith_G1", "smith_G2", "smith_lambda", "to_local", "to_world",
]
