"""Putting a policy on a robot: the fast samplers (:mod:`.fast`, ONNX Runtime and OpenVINO beside it) and the
policy server, client and runner."""
