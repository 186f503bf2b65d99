"""The Python API refuses what would give NaN, wrong-shaped or poisoned actions."""

from __future__ import annotations

import pytest
import torch

from mamba_policy.policy import DiffusionPolicy

from hostile_helpers import POINTS


@pytest.fixture(scope="module")
def policy(checkpoint):
    return DiffusionPolicy.from_pretrained(checkpoint).eval()


def obs(B=2, To=2, P=POINTS, C=3, Ds=9):
    g = torch.Generator().manual_seed(0)
    return {"point_cloud": torch.randn(B, To, P, C, generator=g), "agent_pos": torch.randn(B, To, Ds, generator=g)}


BAD = {
    "batch 0": (dict(obs=obs(B=0)), "with B, P ≥ 1"),
    "0 points": (dict(obs=obs(P=0)), "with B, P ≥ 1"),
    "4 channels": (dict(obs=obs(C=4)), "point_cloud must have shape"),
    "channels first": (dict(obs={**obs(), "point_cloud": obs()["point_cloud"].transpose(2, 3)}),
                       "point_cloud must have shape"),
    "tensor not dict": (dict(obs=obs()["point_cloud"]), "must be a dict"),
    "int cloud": (dict(obs={**obs(), "point_cloud": obs()["point_cloud"].long()}), "floating-point"),
    "nan state": (dict(obs={**obs(), "agent_pos": obs()["agent_pos"] * float("nan")}), "agent_pos contains NaN"),
    "generator": (dict(obs=obs(), generator=0), "generator must be a torch.Generator"),
    "nan noise": (dict(obs=obs(), noise=torch.full((2, 4, 4), float("nan"))), "noise contains NaN"),
    "noise shape": (dict(obs=obs(), noise=torch.zeros(2, 4, 3)), "noise must have shape"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_inputs_to_predict_action_chunk(policy, case):
    kwargs, message = BAD[case]
    with pytest.raises(ValueError, match=message):
        policy.predict_action_chunk(**kwargs)


def test_the_valid_call_gives_finite_actions(policy):
    assert torch.isfinite(policy.predict_action_chunk(obs(), generator=torch.Generator().manual_seed(0))).all()


def test_a_broken_normaliser_in_memory_is_an_error_not_nan_actions(checkpoint):
    policy = DiffusionPolicy.from_pretrained(checkpoint).eval()
    policy.normalizer.action__scale[0] = 0.0
    with pytest.raises(ValueError, match="NaN or inf actions"):
        policy.predict_action_chunk(obs())


def test_select_action_refuses_a_batch_change(policy):
    policy.reset()
    one = {k: v[0, 0] for k, v in obs().items()}
    assert policy.select_action(one).shape == (4,)
    four = {k: v[:, 0] for k, v in obs(B=4).items()}
    with pytest.raises(ValueError, match="batch or points changed.*reset"):
        policy.select_action(four)
    policy.reset()
    assert policy.select_action(four).shape == (4, 4)


def test_a_rejected_step_does_not_poison_the_history(policy):
    policy.reset()
    good = {k: v[0, 0] for k, v in obs().items()}
    bad = {**good, "agent_pos": good["agent_pos"] * float("nan")}
    policy.select_action(good)
    history = [h[1].clone() for h in policy._obs_history]
    with pytest.raises(ValueError, match="agent_pos contains NaN"):
        policy.select_action(bad)
    assert all(torch.equal(a, h[1]) for a, h in zip(history, policy._obs_history))
    for _ in range(5):  # through a fresh chunk: the history holds only finite steps
        assert torch.isfinite(policy.select_action(good)).all()
