"""Spherical IFD: rotated zonal harmonics, environment maps, BRDFs and shading (paper §4.2, §5.2).

Main entry points: :class:`SphericalIFD` (``nn.Module``) and :func:`spherical_ifd` (functional);
BRDFs :class:`Lambert`, :class:`Phong`, :class:`GGX`, :class:`AnisotropicGGX`, :class:`MERL`;
maps :func:`read_envmap`, :func:`write_envmap`, :func:`sh_project`; :func:`real_sh`.
"""
from .brdf import BRDF, GGX, AnisotropicGGX, Lambert, Phong, SumBRDF
from .directions import condition_numbers, optimize_directions, sh_to_ifd_weights, zh_directions, zh_matrices
from .envmap import (
    bundled_envmap_names,
    bundled_envmap_path,
    check_envmap,
    downsample_envmap,
    envmap_directions,
    envmap_solid_angles,
    load_bundled_envmap,
    read_envmap,
    sh_project,
    sh_synthesize,
    write_envmap,
)
from .gbuffer import decode_normal_map, eye_direction, heightfield_gbuffer, normal_map_gbuffer, sphere_gbuffer
from .inverse import FixedGeometryShader, LightingFit, envmap_peaks, fit_lighting, splat_lights
from .harmonics import real_sh
from .lights import extract_lights
from .merl import MERL, read_merl, write_merl
from .shading import (
    ShadingOptions,
    PrefilteredEnvironment,
    ShadingTables,
    SphericalIFD,
    build_shading_tables,
    environment_from_sh,
    prefilter_environment,
    shade_prefiltered,
    shade_reference,
    spherical_ifd,
)

__all__ = [
    "real_sh",
    "zh_directions",
    "zh_matrices",
    "condition_numbers",
    "optimize_directions",
    "sh_to_ifd_weights",
    "read_envmap",
    "write_envmap",
    "check_envmap",
    "sh_project",
    "sh_synthesize",
    "downsample_envmap",
    "envmap_directions",
    "envmap_solid_angles",
    "bundled_envmap_names",
    "bundled_envmap_path",
    "load_bundled_envmap",
    "BRDF",
    "Lambert",
    "Phong",
    "GGX",
    "AnisotropicGGX",
    "SumBRDF",
    "MERL",
    "read_merl",
    "write_merl",
    "extract_lights",
    "SphericalIFD",
    "ShadingOptions",
    "spherical_ifd",
    "shade_reference",
    "PrefilteredEnvironment",
    "prefilter_environment",
    "environment_from_sh",
    "ShadingTables",
    "build_shading_tables",
    "shade_prefiltered",
    "sphere_gbuffer",
    "heightfield_gbuffer",
    "eye_direction",
    "decode_normal_map",
    "normal_map_gbuffer",
    "FixedGeometryShader",
    "LightingFit",
    "fit_lighting",
    "envmap_peaks",
    "splat_lights",
]
