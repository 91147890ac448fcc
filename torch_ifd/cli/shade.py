"""``torch-ifd shade``: a sphere, or a tangent-space normal map seen straight on, lit by an
environment map with a BRDF by spherical IFD, tone mapped by :func:`torch_ifd.tonemap.tonemap`.
"""
from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

from .._formats import SUPPORTED_EXTENSIONS, is_image_path
from ._common import (EXIT_FAILED, EXIT_OK, PROG, CLIError, auto_or, compile_progress, exposure, nonempty_path, notes,
                      number, torch_device)
from .files import prepare_folders

__all__ = ["add_parser", "run_shade", "DEFAULT_ALPHA", "PLASTIC_ALBEDO"]

#: the default material, a glossy plastic whose highlight shows the map (chosen by eye on the five
#: bundled maps, benchmarks/bench_shade_default.py): GGX roughness and the plastic's diffuse albedo
DEFAULT_ALPHA = 0.1
PLASTIC_ALBEDO = 0.1


def add_parser(sub) -> None:
    """Add the ``shade`` sub-command to the sub-parsers ``sub``."""
    s = sub.add_parser(
        "shade",
        help="render a sphere lit by an environment map (spherical IFD)",
        description=(
            "Render a sphere lit by an equirectangular environment map (EXR/HDR) by spherical IFD. The default "
            "material is a glossy plastic: Lambert diffuse (--albedo, 0.1) plus GGX specular (--alpha 0.1, --f0 0.04), "
            "whose highlight mirrors the map's sun, windows or lamps. PNG/JPEG are "
            "tone mapped (exposure, then gamma 2.2); TIFF keeps float radiance."
        ),
    )
    s.add_argument("envmap", type=nonempty_path, metavar="ENVMAP",
                   help="equirectangular .exr/.hdr map (2:1), or a bundled map: city, courtyard, forest, interior, studio")
    s.add_argument("-o", "--output", type=nonempty_path, metavar="OUT", required=True, help="output image (.png/.jpg 8-bit tone-mapped, .tif float)")
    s.add_argument("--brdf", choices=("plastic", "ggx", "lambert", "phong"), default="plastic",
                   help="material: plastic = lambert + ggx (default), ggx = specular only, lambert = diffuse only, phong")
    s.add_argument("--albedo", type=number(float, 0.0, 1.0), default=None,
                   help=f"diffuse reflectance in [0, 1] of lambert and plastic (default 1 for lambert, {PLASTIC_ALBEDO:g} "
                        "for plastic)")
    s.add_argument("--alpha", type=number(float, 0.1, 1.0), default=DEFAULT_ALPHA,
                   help=f"GGX roughness in [0.1, 1] (the tabulated range): larger = blurrier highlight (default {DEFAULT_ALPHA:g})")
    s.add_argument("--f0", type=number(float, 0.0, 1.0), default=0.04,
                   help="GGX reflectance at normal incidence in [0, 1]: 0.04 plastic/glass, ~1 metal (default 0.04)")
    s.add_argument("--exponent", type=number(float, 1.0, 300.0), default=32.0,
                   help="Phong exponent in [1, 300] (the tabulated range): larger = sharper (default 32)")
    s.add_argument("--order", type=number(int, 1, 32), default=12, help="number of SH bands N in [1, 32] (default 12)")
    s.add_argument("--lights", type=number(int, 0, 65536), default=256,
                   help="brightest texels shaded exactly as point lights, in [0, 65536]; 0 = plain IFD (default 256)")
    s.add_argument("--residual-samples", type=auto_or(number(int, 0, 4096)), default="auto", metavar="{auto,S}",
                   help="directions per pixel that correct what the SH bands miss of a GGX lobe (grazing views, "
                        "fine map detail), an integer in [0, 4096] or auto: 128 for --alpha >= 0.3, up to 256 for sharper "
                        "lobes, 0 with --lights 0 (default auto); 0 turns it off")
    s.add_argument("--size", type=number(int, 1, 8192), default=None,
                   help="output width and height of the sphere in [1, 8192] pixels (default 256)")
    s.add_argument("--normals", type=nonempty_path, metavar="NORMAL_MAP",
                   help="relight this tangent-space normal map (PNG/JPEG/TIFF, 8/16-bit or float) seen straight on, "
                        "instead of a sphere; the output has its size")
    s.add_argument("--normal-convention", choices=("opengl", "directx"), default="opengl",
                   help="green channel of --normals: opengl = +Y up (Blender, glTF; default), directx = +Y down (Unreal)")
    s.add_argument("--albedo-map", type=nonempty_path, metavar="IMAGE",
                   help="with --normals: diffuse colour image of the same size (8/16-bit sRGB, float TIFF linear)")
    s.add_argument("--roughness-map", type=nonempty_path, metavar="IMAGE",
                   help="with --normals: gray roughness image r in [0, 1] of the same size; GGX alpha = r**2, "
                        "raised to 0.1 where lower")
    s.add_argument("--exposure", type=exposure, default="auto", metavar="STOPS",
                   help="tone-mapping exposure in stops (linear radiance x 2**STOPS before gamma 2.2); 'auto' (default) "
                        "maps the sphere's median luminance to mid-grey 0.18")
    s.add_argument("--device", type=torch_device, default=None, help="torch device (default cpu)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    s.set_defaults(run=run_shade)


def _make_brdf(sphere, args):
    if args.brdf == "ggx":
        return sphere.GGX(alpha=args.alpha, f0=args.f0)
    if args.brdf == "lambert":
        return sphere.Lambert(albedo=1.0 if args.albedo is None else args.albedo)
    if args.brdf == "plastic":
        return sphere.SumBRDF(sphere.GGX(alpha=args.alpha, f0=args.f0),
                              sphere.Lambert(albedo=PLASTIC_ALBEDO if args.albedo is None else args.albedo))
    return sphere.Phong(exponent=args.exponent)


def _check_output(args, env_path: Path, bundled: bool) -> Path:
    """``-o``: an image path that is no input and, without ``--overwrite``, does not exist; its folder writable."""
    out = Path(args.output)
    if not bundled and out.resolve() == env_path.resolve():
        raise CLIError(f"output '{out}' would overwrite the input environment map")
    if not is_image_path(out):
        raise CLIError(f"-o '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff")
    for flag, image in _normal_inputs(args):
        if out.resolve() == Path(image).resolve():
            raise CLIError(f"output '{out}' would overwrite the input {flag} '{image}'; choose another output")
    if os.path.lexists(out) and not args.overwrite:
        raise CLIError(f"output '{out}' exists; pass --overwrite to replace it")
    prepare_folders([(env_path, out)], create=False)
    return out


def _read_environment(args, env_path: Path, bundled: bool):
    from .. import sphere

    try:
        with notes():
            env = sphere.load_bundled_envmap(args.envmap) if bundled else sphere.read_envmap(env_path)
        sphere.check_envmap(env)
    except (ValueError, OSError, ImportError, TypeError) as e:
        raise CLIError(f"cannot read environment map '{env_path}': {e}", code=EXIT_FAILED) from None
    return env


def _write_radiance(out: Path, radiance, inside, args, info=None, transparent: bool = False) -> str:
    """Write linear ``radiance``: float TIFF as is, PNG/JPEG tone mapped (``--exposure``); returns the
    exposure note of the summary line. ``transparent``: a PNG gets ``inside`` as its alpha."""
    import torch

    from ..io import write_image
    from ..tonemap import tonemap

    if out.suffix.lower() in (".tif", ".tiff"):
        write_image(out, radiance, bit_depth=32, overwrite=args.overwrite, info=info)
        return ""
    ldr, stops = tonemap(radiance, args.exposure, mask=inside)
    if transparent and out.suffix.lower() == ".png":  # transparent background around the sphere
        ldr = torch.cat([ldr, inside.float()], dim=1)
    write_image(out, ldr, bit_depth=8, overwrite=args.overwrite, info=info)
    return f", exposure {stops:+.2f} stops"


def run_shade(args) -> int:
    from ..sphere.envmap import bundled_envmap_names

    _check_normal_options(args)
    names = bundled_envmap_names()
    env_path = Path(args.envmap)
    bundled = not env_path.exists() and args.envmap in names
    if not bundled and not env_path.is_file():
        raise CLIError(
            f"no such environment map: '{env_path}' (give an .exr/.hdr file or one of the bundled maps: {', '.join(names)})"
        )
    out = _check_output(args, env_path, bundled)
    if args.residual_samples not in ("auto", 0) and args.brdf not in ("ggx", "plastic"):
        raise CLIError(f"--residual-samples {args.residual_samples} needs a GGX lobe (--brdf ggx or plastic), got "
                       f"--brdf {args.brdf}; leave it at auto or 0")
    with compile_progress("shading", args.device):
        return _shade_checked(args, env_path, bundled, out)


def _shade_checked(args, env_path: Path, bundled: bool, out: Path) -> int:
    import torch

    device = args.device or torch.device("cpu")
    maps = _load_normal_maps(args) if args.normals else None  # sizes checked before the map is read
    env = _read_environment(args, env_path, bundled)
    if maps is not None:
        return _relight_normal_map(args, env, maps, out, device)
    return _render_sphere(args, env, out, device)


def _render_sphere(args, env, out: Path, device) -> int:
    """``shade`` without ``--normals``: a sphere seen from -y, on a transparent background (PNG)."""
    import torch

    from .. import sphere

    args.size = 256 if args.size is None else args.size
    brdf = _make_brdf(sphere, args)
    t0 = time.perf_counter()
    with torch.no_grad():
        shader = sphere.SphericalIFD(brdf, order=args.order, lights=args.lights,
                                     residual_samples=args.residual_samples).to(device)
        shader.prefilter(env.to(device=device, dtype=torch.float32))
        g = sphere.sphere_gbuffer(args.size, eye=(0.0, -1.0, 0.0), dtype=torch.float32)
        inside = g["mask"].to(device)
        radiance = shader(g["normal"].to(device), g["view"].to(device), tangent=g["tangent"].to(device), mask=inside)
        radiance = (radiance * inside).cpu().float().clamp_min(0)
        inside = inside.cpu()
    elapsed = time.perf_counter() - t0
    exposure = _write_radiance(out, radiance, inside, args, transparent=True)
    print(f"rendered a {args.size}x{args.size} sphere ({args.brdf}, N={args.order}, {args.lights} lights{exposure}) "
          f"in {elapsed:.2f} s -> {out}")
    return EXIT_OK


def _normal_inputs(args) -> List[Tuple[str, str]]:
    return [(f, v) for f, v in (("--normals", args.normals), ("--albedo-map", args.albedo_map),
                                ("--roughness-map", args.roughness_map)) if v]


def _check_normal_options(args) -> None:
    """Option combinations of ``shade --normals``, refused before any file is read (exit 2)."""
    if not args.normals:
        for flag, value in (("--albedo-map", args.albedo_map), ("--roughness-map", args.roughness_map)):
            if value:
                raise CLIError(f"{flag} needs --normals (the maps texture a relit normal map, not the sphere)")
        return
    if args.size is not None:
        raise CLIError("--size does not apply with --normals: the output has the normal map's size")
    if args.roughness_map and args.brdf not in ("ggx", "plastic"):
        raise CLIError(f"--roughness-map needs a GGX material (--brdf ggx or plastic), got --brdf {args.brdf}")
    for flag, image in _normal_inputs(args):
        if not Path(image).is_file():
            raise CLIError(f"{flag}: no such image file: '{image}'")
        if not is_image_path(Path(image)):
            raise CLIError(f"{flag}: '{image}' is not a supported image (expected {', '.join(SUPPORTED_EXTENSIONS)})")


def _load_normal_maps(args) -> Dict[str, object]:
    """Decoded ``--normals`` (unit tangent normals), ``--albedo-map`` (linear) and ``--roughness-map`` (alpha)."""
    import torch

    from ..io import read_image
    from ..sphere.gbuffer import decode_normal_map
    from ..tonemap import srgb_to_linear

    loaded = {}
    for flag, image in _normal_inputs(args):
        try:
            with notes():
                loaded[flag] = read_image(image, dtype=torch.float64)
        except ValueError as e:
            raise CLIError(f"{flag}: {e}", code=EXIT_FAILED) from None
    normal_img, normal_info = loaded["--normals"]
    H, W = normal_img.shape[-2:]
    for flag, (img, _) in loaded.items():
        if tuple(img.shape[-2:]) != (H, W):
            raise CLIError(f"{flag} '{getattr(args, flag[2:].replace('-', '_'))}' is {img.shape[-1]}x{img.shape[-2]} "
                           f"but --normals '{args.normals}' is {W}x{H} (W x H): give images of the same size")
    try:
        normals = decode_normal_map(normal_img, args.normal_convention, name=f"--normals '{args.normals}'")
    except ValueError as e:
        raise CLIError(str(e)) from None
    if normal_info.channels == 4:
        print(f"{PROG}: note: --normals '{args.normals}': alpha channel ignored", file=sys.stderr)
    maps = {"normals": normals, "info": normal_info, "albedo": None, "alpha": None}
    if "--albedo-map" in loaded:
        img, info = loaded["--albedo-map"]
        colour = img[:, :3] if info.channels >= 3 else img[:, :1].expand(-1, 3, -1, -1)
        if info.bit_depth != 32:  # 8/16-bit colour textures are sRGB-encoded
            colour = srgb_to_linear(colour)
        if bool((colour < 0).any()):
            raise CLIError(f"--albedo-map '{args.albedo_map}' has negative values (albedo must be >= 0)")
        maps["albedo"] = colour
    if "--roughness-map" in loaded:
        img, info = loaded["--roughness-map"]
        if info.channels >= 3 and not bool((img[:, :3] == img[:, :1]).all()):
            raise CLIError(f"--roughness-map '{args.roughness_map}' must be gray (its R, G and B differ)")
        rough = img[:, :1]
        if bool((rough < 0).any()) or bool((rough > 1).any()):
            raise CLIError(f"--roughness-map '{args.roughness_map}' must hold values in [0, 1], got "
                           f"[{float(rough.min()):.3g}, {float(rough.max()):.3g}]")
        maps["alpha"] = (rough * rough).clamp(0.1, 1.0)  # the tabulated GGX range starts at 0.1
    return maps


def _relight_normal_map(args, env, maps, out: Path, device) -> int:
    """``shade --normals``: a material preview of the normal map (and maps) under ``env``, seen straight on."""
    import torch

    from .. import sphere
    from .._version import __version__
    from ..io import ImageInfo

    g = sphere.normal_map_gbuffer(maps["normals"].to(torch.float32), eye=(0.0, -1.0, 0.0))
    normal, view, tangent, inside = (g[k].to(device) for k in ("normal", "view", "tangent", "mask"))
    albedo = None if maps["albedo"] is None else maps["albedo"].to(device=device, dtype=torch.float32)
    alpha = maps["alpha"]
    t0 = time.perf_counter()

    def shade(brdf, params=None, **options):
        shader = sphere.SphericalIFD(brdf, order=args.order, lights=args.lights, **options).to(device)
        shader.prefilter(env.to(device=device, dtype=torch.float32))
        return shader(normal, view, tangent=tangent, params=params, mask=inside)

    with torch.no_grad():
        diffuse_albedo = 1.0 if args.brdf == "lambert" else PLASTIC_ALBEDO
        diffuse_albedo = diffuse_albedo if args.albedo is None else args.albedo
        if args.brdf in ("ggx", "plastic"):
            if alpha is None:
                specular = shade(sphere.GGX(alpha=args.alpha, f0=args.f0), residual_samples=args.residual_samples)
            else:
                lo, hi = float(alpha.min()), float(alpha.max())
                if hi - lo < 1e-6 * hi:  # a constant map: one alpha, no parameter table
                    specular = shade(sphere.GGX(alpha=lo, f0=args.f0), residual_samples=args.residual_samples)
                else:  # tabulate only the range the map uses, about one node per 15% of alpha
                    nodes = min(16, max(2, math.ceil(math.log(hi / lo) / math.log(1.15)) + 1))
                    specular = shade(sphere.GGX(alpha=math.sqrt(lo * hi), f0=args.f0),
                                     params={"alpha": alpha.to(device=device, dtype=torch.float32)},
                                     param_range=(lo, hi), param_samples=nodes,
                                     residual_samples=args.residual_samples)
            if args.brdf == "plastic":
                diffuse = shade(sphere.Lambert(albedo=1.0))
                radiance = specular + diffuse * (diffuse_albedo if albedo is None else albedo)
            else:  # a metal: the albedo image tints its reflection
                radiance = specular if albedo is None else specular * albedo
        else:
            brdf = sphere.Lambert(albedo=1.0) if args.brdf == "lambert" else sphere.Phong(exponent=args.exponent)
            scale = (diffuse_albedo if args.brdf == "lambert" else 1.0) if albedo is None else albedo
            radiance = shade(brdf) * scale
        radiance = (radiance * inside).cpu().float().clamp_min(0)
        inside = inside.cpu()
    elapsed = time.perf_counter() - t0
    H, W = radiance.shape[-2:]
    what = ", ".join([args.brdf, f"{args.normal_convention} normals"] + (["albedo map"] if albedo is not None else [])
                     + (["roughness map"] if alpha is not None else []))
    ext = out.suffix.lower()
    # the preview keeps the normal map's resolution (DPI) and says in PNG text how it was made
    text = (("Software", f"{PROG} {__version__}"),
            ("Description", f"{PROG} shade {args.envmap} --normals {args.normals}: {what}, N={args.order}"))
    info = ImageInfo(bit_depth=8, channels=3, format="png", dpi=maps["info"].dpi, text=text if ext == ".png" else ())
    exposure = _write_radiance(out, radiance, inside, args, info=info)
    print(f"relit a {W}x{H} normal map ({what}, N={args.order}, {args.lights} lights{exposure}) in {elapsed:.2f} s -> {out}")
    return EXIT_OK
