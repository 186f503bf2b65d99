"""The torch-free runtime of an exported policy (``mamba-policy export``): numpy, ONNX Runtime or OpenVINO,
fpsample for the depth → cloud path, msgpack and websockets to serve. Importing it never imports torch.

``EdgePolicy(DIR).select_action(obs)``; ``select_action_from_depth(depth, joint_state)``;
``mamba-policy-edge serve DIR`` (the protocol of ``mamba-policy serve``); ``edge.cli.make_service`` for the
runner's ``InProcessClient``.
"""

from .policy import EdgePolicy, read_manifest

__all__ = ["EdgePolicy", "read_manifest"]
