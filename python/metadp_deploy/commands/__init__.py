"""One module per ``metadp-deploy`` sub-command.

Each module defines ``HELP`` (one line), ``configure(parser)`` (adds its arguments) and ``main(args) -> int``
(runs it and returns the exit code). Modules import heavy libraries (torch, pybullet, zenoh) inside
``main``, so that ``metadp-deploy --help`` stays fast.
"""
