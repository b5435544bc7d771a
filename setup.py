"""Packaging for sb3-coql. Pinned versions that are known to work together live in constraints.txt."""

from setuptools import find_packages, setup

with open("README.md", encoding="utf-8") as readme:
    long_description = readme.read()

setup(
    name="sb3-coql",
    version="0.1.0",
    description="Offline RL with diffusion policies for Stable-Baselines3: Consistent Q-Learning and its baselines",
    long_description=long_description,
    long_description_content_type="text/markdown",
    packages=find_packages(include=["sb3_coql", "sb3_coql.*"]),
    # The RL Zoo hyperparameter files, found from the installed package (sb3_coql.common.hyperparameters).
    package_data={"sb3_coql": ["zoo/configs/*.yml", "zoo/configs/README.md"]},
    python_requires=">=3.10",
    install_requires=[
        "torch>=2.3",
        "stable-baselines3>=2.9.2,<3.0",
        "gymnasium>=1.4.0,<1.5",
        "minari[create,hdf5]>=0.5.4,<0.6",
        "numpy>=1.26",
        "tqdm",
        "rich",
        "pyyaml",
    ],
    extras_require={
        "mujoco": ["mujoco==3.11.0", "gymnasium-robotics>=1.4.2,<1.5"],
        "plots": ["matplotlib"],
        # benchmarks/: figures, and rliable's stratified-bootstrap confidence intervals (Agarwal et al. 2021).
        "benchmarks": ["matplotlib", "rliable"],
        # `python -m sb3_coql.datasets build`: the RL Zoo's SAC hyperparameters and algorithm table, MuJoCo envs.
        "datasets": ["rl_zoo3>=2.9.2", "mujoco==3.11.0"],
        # optuna>=4: rl_zoo3 opens `--storage x.log` as optuna.storages.journal.JournalFileBackend (new in 4.0).
        # pandas writes the --optimize report, moviepy the record_video mp4, tensorboard the -tb logs.
        "zoo": ["rl_zoo3[plots]>=2.9.2", "requests", "pandas", "optuna>=4.0", "moviepy", "tensorboard"],
        "tests": [
            "ruff",
            "pytest",
            "pytest-xdist",
            "hypothesis",
            "tensorboard",
            "matplotlib",
            "moviepy",
            "diffusers",
            "mujoco==3.11.0",
            "gymnasium-robotics>=1.4.2,<1.5",
        ],
    },
    license="MIT",
    classifiers=["Programming Language :: Python :: 3", "Topic :: Scientific/Engineering :: Artificial Intelligence"],
)
