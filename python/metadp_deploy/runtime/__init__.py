"""The robot runtime: Zenoh nodes, message schemas, safety, the servo loop and episode running.

Import the submodules you need (nothing heavy is imported here):
:mod:`~metadp_deploy.runtime.messages`, :mod:`~metadp_deploy.runtime.session`,
:mod:`~metadp_deploy.runtime.safety`, :mod:`~metadp_deploy.runtime.driver`,
:mod:`~metadp_deploy.runtime.nodes`,
:mod:`~metadp_deploy.runtime.episode`, :mod:`~metadp_deploy.runtime.embedded` (the all-in-one twin run).
See ``README.md`` next to this file.
"""
