"""smerl_dmc: SMERL (Structured Maximum-Entropy RL) on a dm_control composer task suite."""

from setuptools import find_packages, setup

setup(
    name="smerl_dmc",
    version="0.1.0",
    description="SMERL (NeurIPS 2020) reference implementation on dm_control composer tasks",
    python_requires=">=3.11",
    packages=find_packages(include=["smerl_dmc*", "tasks*", "agents*", "launchers*"]),
    install_requires=[
        "torch==2.13.0",
        "dm-control==1.0.50",
        "mujoco==3.17.0",
        "dm-env>=1.6",
        "absl-py>=2.0",
        "ml-collections>=1.0",
        "numpy>=1.26",
        "matplotlib>=3.8",
        "rerun-sdk==0.41.*",
        # the report's aggregate statistics (IQM, probability of improvement); its bootstrap
        # library arch 7 does not import under pandas 3
        "rliable==1.2.0",
        "pandas>=2.0,<3",
        # its package data holds the Gym MuJoCo models of the paper's code (robot="gym")
        "gymnasium>=1.0",
    ],
    extras_require={
        "test": ["pytest>=8", "pytest-xdist>=3.5", "ruff>=0.6", "shimmy>=2.0", "imageio>=2.30",
                 "stable-baselines3>=2.3"],
        "bench": ["shimmy>=2.0", "imageio>=2.30", "stable-baselines3>=2.3"],
        "ray": ["ray[default]>=2.40"],
    },
)
