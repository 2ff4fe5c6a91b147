"""Install the ``ibmvs`` library and the ``ibmvs`` command.

The Click application lives in the top-level ``cli/`` folder and is installed as the package
``ibmvs_cli`` so that it cannot shadow anybody else's ``cli`` module.
"""
from setuptools import find_packages, setup

VERSION = "0.1.0"

setup(
    name="ibmvs",
    version=VERSION,
    description="IB-MVS: iterative deep multi-view stereo based on binary decisions",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.10",
    packages=find_packages(include=["ibmvs", "ibmvs.*"]) + ["ibmvs_cli"],
    package_dir={"ibmvs_cli": "cli"},
    package_data={"ibmvs": ["weights/*.pt", "weights/*.json"]},
    include_package_data=True,
    install_requires=[
        # 2.13.0 (CPU build on the development machines) and 2.11 (GPU machines) both satisfy it.
        "torch>=2.11,<2.14",
        "numpy>=1.24",
        "click>=8.1",
        "pillow>=9.0",
        "plyfile>=1.0",
        "scipy>=1.10",
    ],
    extras_require={
        "test": ["pytest>=7", "hypothesis>=6", "pycolmap>=3.10"],
    },
    entry_points={"console_scripts": ["ibmvs=ibmvs_cli.main:main"]},
)
