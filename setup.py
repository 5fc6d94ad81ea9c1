from pathlib import Path

from setuptools import find_packages, setup

version = {}
exec(Path(__file__).with_name("pcdet_bevmae").joinpath("version.py").read_text(), version)

setup(
    name="pcdet_bevmae",
    version=version["__version__"],
    description="BEV-MAE masked-autoencoder pre-training of sparse-conv LiDAR encoders, as an OpenPCDet plugin",
    long_description=Path(__file__).with_name("README.md").read_text(encoding="utf-8"),
    long_description_content_type="text/markdown",
    packages=find_packages(include=["pcdet_bevmae", "pcdet_bevmae.*"]),
    package_data={"pcdet_bevmae.probe": ["paper_ablations.csv"]},
    python_requires=">=3.9",
    install_requires=[
        # A range, so a CUDA build that is already installed is kept.
        "torch>=2.1,<3",
        "numpy>=1.23",
        "numba>=0.57",
        "pyyaml>=5.4",
        "easydict>=1.9",
        "tqdm>=4.60",
        "tensorboardX>=2.5",
    ],
    extras_require={
        # spconv ships one wheel per CUDA version; pick exactly one of these (two in one environment share the
        # `spconv` folder: the package refuses to import then, naming the fix). docs/install.md has the table.
        "cpu": ["spconv>=2.3"],
        "cu118": ["spconv-cu118>=2.3"],
        "cu121": ["spconv-cu121>=2.3"],
        "cu124": ["spconv-cu124>=2.3"],
        "cu126": ["spconv-cu126>=2.3"],
        "test": ["pytest>=7", "pytest-xdist>=3", "shapely>=2.0"],
        # tools/visualize.py, the TensorBoard pictures and the probe's plots.
        "viz": ["matplotlib>=3.6"],
        # tools/create_infos.py nuscenes. The devkit pins numpy < 2: give it an environment of its own (README).
        "nuscenes": ["nuscenes-devkit>=1.2.0"],
        # tools/create_infos.py waymo (no TensorFlow; numba, a core dependency, speeds up the record checksums).
        "waymo": ["protobuf>=3.20"],
    },
    entry_points={"console_scripts": ["bevmae-train=pcdet_bevmae.engine.train_cli:main"]},
)
