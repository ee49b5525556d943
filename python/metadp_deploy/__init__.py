"""metadp-deploy: a real-robot deployment stack for MetaDP, the keypose diffusion policy.

Subpackages (imported on demand; importing this package pulls in no SDK, no torch and no simulator):

- ``metadp_deploy.pointcloud``: depth → world point maps, cropping, farthest point sampling (Rust core).
- ``metadp_deploy.policy``: the MetaDP model, diffusion, training, inference and checkpoints.
- ``metadp_deploy.data``: the episode store, keypose discovery, meta-manipulation labels, datasets, importers.
- ``metadp_deploy.sim``: the PyBullet twin (robots, cameras, tasks, UR controller emulator).
- ``metadp_deploy.robots``: the common robot interface and the UR3 / Panda drivers.
- ``metadp_deploy.runtime``: Zenoh nodes, the control loop and the episode runner.
- ``metadp_deploy.calibration`` / ``metadp_deploy.capture``: hand-eye calibration and demonstration capture.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("metadp-deploy")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
