"""Installable package for torch_ifd (Isotropic Filter Decomposition in PyTorch)."""
from pathlib import Path

from setuptools import find_packages, setup

here = Path(__file__).parent
version = {}
exec((here / "torch_ifd" / "_version.py").read_text(), version)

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
    install_requires=[
        "torch>=2.1",
        "kornia>=0.7",
        "scikit-image>=0.21",
        "numpy>=1.23",
        "scipy>=1.10",
        "numba>=0.59",
        "OpenEXR>=3.2",
        "imageio>=2.30",
        "Pillow>=10.1",  # photos: EXIF orientation, ICC, CMYK/palette; labelled figures (ImageFont size)
        "pypng>=0.20220715",
        "tifffile>=2023.1",
        "imagecodecs>=2023.1",  # Radiance .hdr environment maps
        "tqdm>=4.60",
    ],
    extras_require={
        "dev": ["pytest>=7", "pytest-xdist>=3", "hypothesis>=6.100", "scikit-learn>=1.2", "matplotlib>=3.6",
                "colour-demosaicing>=0.2.4", "opencv-python-headless>=4.8"],
        # the simulated camera pipeline (torch_ifd.camera): Bayer demosaicking
        "camera": ["colour-demosaicing>=0.2.4"],
        "docs": ["sphinx>=7", "numpydoc>=1.6", "matplotlib>=3.6", "sphinx-mathjax-offline>=0.0.2"],
    },
    entry_points={"console_scripts": ["torch-ifd=torch_ifd.cli:main"]},
    classifiers=[
        "Programming Language :: Python :: 3",
        "Topic :: Scientific/Engineering :: Image Processing",
    ],
)
