"""Installable package for torch_ifd (Isotropic Filter Decomposition in PyTorch)."""
from pathlib import Path

from setuptools import find_packages, setup

here = Path(__file__).parent
version = {}
exec((here / "torch_ifd" / "_version.py").read_text(), version)

#: optional parts: HDR environment maps (.exr, and .hdr through imagecodecs; the bundled maps are
#: .exr), TIFF photos, inverse rendering (scipy's solvers) and the command line (progress bars, the
#: demo image, and the formats its commands read)
EXTRAS = {
    "exr": ["OpenEXR>=3.2", "imagecodecs>=2023.1"],
    "tiff": ["tifffile>=2023.1"],
    "inverse": ["scipy>=1.10"],
    # the simulated camera pipeline (torch_ifd.camera): Bayer demosaicking
    "camera": ["colour-demosaicing>=0.2.4"],
}
EXTRAS["cli"] = ["tqdm>=4.60"] + EXTRAS["exr"] + EXTRAS["tiff"]
ALL = sorted({req for reqs in EXTRAS.values() for req in reqs})

setup(
    name="torch-ifd",
    version=version["__version__"],
    description="Fast spatially varying, anisotropic filtering by Isotropic Filter Decomposition",
    long_description=(here / "README.md").read_text(),
    long_description_content_type="text/markdown",
    packages=find_packages(include=["torch_ifd", "torch_ifd.*"]),
    package_data={"torch_ifd": ["data/*", "data/*/*"]},
    license="MIT",
    python_requires=">=3.9",
    # torch is deliberately unpinned beyond a floor: users elsewhere need other builds/versions.
    # the core library (planar filtering, spherical shading, smoothing, denoising): torch, kornia,
    # numba; Pillow and pypng read and write photos (torch_ifd.io). File formats and parts that only
    # some users need are extras; "dev" (the README's test set-up) installs them all.
    install_requires=[
        "torch>=2.1",
        "kornia>=0.7",
        "scikit-image>=0.21",  # the core's image toolkit (and the command line's demo image)
        "numpy>=1.23",
        "numba>=0.59",
        "Pillow>=10.1",  # photos: EXIF orientation, ICC, CMYK/palette; labelled figures (ImageFont size)
        "pypng>=0.20220715",  # 16-bit colour PNG (Pillow cannot write it)
    ],
    extras_require={
        "exr": EXTRAS["exr"],
        "tiff": EXTRAS["tiff"],
        "inverse": EXTRAS["inverse"],
        "cli": EXTRAS["cli"],
        "camera": EXTRAS["camera"],
        "all": ALL,
        "dev": ALL + ["pytest>=7", "pytest-xdist>=3", "hypothesis>=6.100", "scikit-learn>=1.2", "matplotlib>=3.6",
                      "scipy>=1.10", "imageio>=2.30", "opencv-python-headless>=4.8"],  # OpenCV: a benchmark peer
        "docs": ["sphinx>=7", "numpydoc>=1.6", "matplotlib>=3.6", "sphinx-mathjax-offline>=0.0.2"],
    },
    entry_points={"console_scripts": ["torch-ifd=torch_ifd.cli:main"]},
    classifiers=[
        "Programming Language :: Python :: 3",
        "Topic :: Scientific/Engineering :: Image Processing",
    ],
)
