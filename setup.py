"""Packaging for torchtraj. Install with the README's command (torch==2.13.0 first)."""
from setuptools import find_packages, setup

setup(
    name="torchtraj",
    version="0.1.0",
    description="Differentiable, batched trajectory optimization (TrajOpt SCO on proxsuite) for PyTorch",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.10",
    packages=find_packages(include=["torchtraj", "torchtraj.*", "envs", "envs.*"]),
    package_data={
        "torchtraj": [
            "kinematics/robots/panda/*.urdf",
            "kinematics/robots/panda/*.srdf",
            "kinematics/robots/panda/*.md",
            "kinematics/robots/panda/meshes/collision/*",
            "kinematics/robots/ur5/*.urdf",
            "kinematics/robots/ur5/*.srdf",
            "kinematics/robots/ur5/*.md",
            "kinematics/robots/ur5/meshes/*.stl",
            "kinematics/robots/ur5/meshes/robotiq/*",
            "kinematics/robots/ur5/meshes/ur5/collision/*",
            "kinematics/robots/fetch/*.urdf",
            "kinematics/robots/fetch/*.srdf",
            "kinematics/robots/fetch/*.md",
            "kinematics/robots/fetch/meshes/*",
            "kinematics/robots/convex/*.npz",
            "data/mbm_panda/*",
            "data/mbm_ur5/*",
            "data/mbm_fetch/*",
            "collision/fits/*.npz",
        ],
    },
    install_requires=[
        "torch>=2.1,<3",
        "numpy>=1.24",
        "pytorch-kinematics>=0.10,<0.11",
        "python-fcl>=0.7,<0.8",
        "proxsuite>=0.8,<0.9",
        "qpsolvers>=4.13,<5",
        "clarabel>=0.9",  # interior-point fallback for QPs proxsuite fails on (torchtraj.sco)
        "trimesh>=4",
        "scipy>=1.10",
        "PyYAML>=6",
        "gymnasium>=1.0,<2",
        "tqdm>=4.60",  # progress of sphere fits and convex decompositions
        "threadpoolctl>=3",  # BLAS limited to one thread inside a planner call (torchtraj.planner)
        "coacd>=1.0.14",  # convex decomposition of concave link meshes (cached; bundled robots ship theirs)
    ],
    extras_require={
        # ray: the distributed tests run in the default suite (about 30 s, a local Ray)
        "test": ["pytest>=8", "matplotlib>=3.7", "tqdm>=4.60", "stable-baselines3>=2.3", "ray>=2.9,<3"],
        # also: pip install --no-deps mpc==0.0.6 (it pins numpy<2 but runs on numpy 2)
        "bench": ["matplotlib>=3.7", "tqdm>=4.60", "osqp>=1.0", "ompl==2.0.1", "tesseract-robotics==0.5.1"],
        "examples": ["matplotlib>=3.7", "tqdm>=4.60", "stable-baselines3>=2.3"],
        # planning problem sets on a Ray cluster (torchtraj.distributed)
        "distributed": ["ray>=2.9,<3", "tqdm>=4.60"],
    },
)
