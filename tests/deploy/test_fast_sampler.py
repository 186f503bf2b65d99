"""The deployment samplers compute the eager policy's actions (fp32 within 1e-4; int8 close)."""

import pytest
import torch
from test_policy import make_batch, make_policy  # tests/ is on sys.path (its conftest.py)

from mamba_policy.deploy.fast import make_sampler


@pytest.mark.parametrize("preset", ["mamba_policy", "mamba_policy_released", "dp3", "mamba_policy_hydra"])
def test_fast_sampler_gives_the_eager_actions(preset):
    extra = ["block.mixer_kwargs.headdim=16", "block.mixer_kwargs.d_state=16"] if preset.endswith("hydra") else []
    policy = make_policy(preset, extra).eval()
    obs = {k: v[:3, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(3, 4, 4)
    eager = policy.predict_action_chunk(obs, noise=noise)
    fast = make_sampler(policy).predict_action_chunk(obs, noise=noise)
    torch.testing.assert_close(fast, eager, atol=1e-4, rtol=0)


def _exported_sampler(runtime: str):
    if runtime == "onnxruntime":
        pytest.importorskip("onnxruntime")
        from mamba_policy.deploy.onnx_sampler import OnnxSampler

        return OnnxSampler
    pytest.importorskip("openvino")
    from mamba_policy.deploy.openvino_sampler import OpenVinoSampler

    return OpenVinoSampler


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("preset", ["mamba_policy", "dp3"])
def test_exported_step_samplers_give_the_eager_actions(preset, runtime, tmp_path):
    policy = make_policy(preset).eval()
    sampler = _exported_sampler(runtime)(policy, threads=1, cache_dir=tmp_path)
    for batch in (1, 3):  # one exported graph per batch size
        obs = {k: v[:batch, :2] for k, v in make_batch().items() if k != "action"}
        noise = torch.randn(batch, 4, 4)
        eager = policy.predict_action_chunk(obs, noise=noise)
        torch.testing.assert_close(sampler.predict_action_chunk(obs, noise=noise), eager, atol=1e-4, rtol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_b1.onnx", "step_b3.onnx"]
    with pytest.raises(ValueError, match="noise must have shape"):
        sampler.predict_action_chunk(obs, noise=torch.randn(batch, 5, 4))


def test_int8_weights_change_actions_a_little(tmp_path):
    """int8 weights (OpenVINO + NNCF): the actions move off fp32's — so the weights really are quantized —
    but by a small fraction of the action range [-1, 1]."""
    pytest.importorskip("nncf")
    policy = make_policy("mamba_policy").eval()
    sampler = make_sampler(policy, "openvino", precision="int8", threads=1)
    obs = {k: v[:2, :2] for k, v in make_batch().items() if k != "action"}
    noise = torch.randn(2, 4, 4)
    err = (sampler.predict_action_chunk(obs, noise=noise) - policy.predict_action_chunk(obs, noise=noise)).abs().max()
    assert 1e-5 < err < 0.05


@pytest.mark.parametrize("backend, precision, message", [
    ("torch", "int8", "needs the openvino backend"), ("onnx", "int8", "needs the openvino backend"),
    ("openvino", "fp16", "unknown precision"), ("tensorrt", "fp32", "unknown inference backend"),
])
def test_reduced_precision_is_refused_where_it_does_not_exist(backend, precision, message):
    with pytest.raises(ValueError, match=message):
        make_sampler(make_policy(), backend, precision=precision)
