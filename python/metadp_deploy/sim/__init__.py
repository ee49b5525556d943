"""The PyBullet twin: UR3 and Panda, RGB-D cameras, tasks with scripted experts, the UR controller emulator.

The source lives in the repository's top-level ``sim/`` folder and is installed as
``metadp_deploy.sim`` (needs the ``sim`` extra: ``pip install 'metadp-deploy[sim]'``).
"""
