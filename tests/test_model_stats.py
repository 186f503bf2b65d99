import pytest

from mamba_policy.config import load_policy_config
from mamba_policy.model_stats import build_on_meta, count_flops
from mamba_policy.nn.fast import enabled_paths, use_fast_paths


@pytest.mark.parametrize("preset,paper,computed", [("mamba_policy", 107_958_272, 93_802_496),
                                                   ("dp3", 603_881_472, 243_171_328)])
def test_flop_counts_do_not_depend_on_the_policy_mode(preset, paper, computed):
    """The paper-convention count (plain convs and attention) and the computed one (every fast path) are
    the same whether the policy was switched to its fast paths or not, and the call leaves its mode as it was."""
    policy = build_on_meta(load_policy_config(preset, task="adroit/pen"))
    for fast in (True, False):
        use_fast_paths(policy, fast, skip=("scan_two_step",))
        before = [type(m) for m in policy.modules()]
        flops = count_flops(policy)
        assert (flops["flops_per_denoiser_call"], flops["flops_computed_per_denoiser_call"]) == (paper, computed)
        assert [type(m) for m in policy.modules()] == before
        assert ("conv_matrix" in enabled_paths(policy)) == fast
