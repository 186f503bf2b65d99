"""Evaluation rollouts in rerun: each episode's clouds at their ticks, the executed actions, every chunk as
the 3-D points its MetaWorld end-effector actions lead through, the outcome; a 200-step MetaWorld episode
written within 2 s."""

import time

import numpy as np
import pytest

from mamba_policy.viz.read import read_recording
from mamba_policy.viz.rollout import RolloutRecorder, chunk_points

TASK = "metaworld/drawer-open"


def test_chunks_become_end_effector_points_and_episodes_keep_apart(tmp_path):
    rng = np.random.default_rng(0)
    rec = RolloutRecorder(tmp_path / "r.rrd", TASK, n_obs_steps=2)
    steps = {0: 0, 1: 0}
    sent = {0: [], 1: []}
    for k in range(3):
        obs = {"point_cloud": rng.uniform(0.1, 0.6, size=(2, 2, 16, 3)).astype(np.float32),
               "agent_pos": rng.uniform(0, 0.5, size=(2, 2, 9)).astype(np.float32)}
        obs["point_cloud"][1, :, -3:] = 0  # episode 1's clouds are padded
        chunks = rng.uniform(-1.2, 1.2, size=(2, 3, 4)).astype(np.float32)
        done = np.array([steps[0] + 3, steps[1] + (2 if k == 2 else 3)])  # episode 1 ends mid-chunk
        rec.chunk([0, 1], obs, chunks, done)
        for e in (0, 1):
            sent[e].extend(chunks[e][: done[e] - steps[e]])
            steps[e] = int(done[e])
        if k == 0:
            first = (obs, chunks)
    rec.episode_end({"index": 1, "seed": 7, "success": True, "steps": steps[1], "reward": 1.0})
    rec.episode_end({"index": 0, "seed": 8, "success": False, "steps": steps[0], "reward": 0.0})
    rec.close()
    r = read_recording(tmp_path / "r.rrd")
    for e in (0, 1):
        root = f"/episodes/{e:03d}"
        actions = r[f"{root}/plots/action"]
        assert [row["tick"] for row in actions.rows] == list(range(steps[e]))
        assert np.allclose(actions.column("Scalars:scalars"), sent[e])
        plans = r[f"{root}/chunk"].rows
        assert [row["tick"] for row in plans] == [0, 3, 6]
    obs, chunks = first
    want = chunk_points(TASK, obs["agent_pos"][1, -1].astype(np.float64), chunks[1])
    assert np.allclose(r["/episodes/001/chunk"].rows[0]["LineStrips3D:strips"][0], want)
    step = np.clip(chunks[1][0, :3], -1, 1) / 100  # MetaWorld moves the target 1 cm per unit action
    assert np.allclose(want[1] - want[0], step)
    clouds = r["/episodes/001/cloud"].rows
    assert [row["tick"] for row in clouds][:2] == [0, 2]  # tick 0 (the reset), then the chunk's last two frames
    assert len(clouds[0]["Points3D:positions"]) == 13  # padding left out
    assert r["/episodes/001/plots/success"].rows[0]["Scalars:scalars"] == [1.0]
    assert r["/episodes/000/plots/success"].rows[0]["Scalars:scalars"] == [0.0]
    outcome = [row for row in r["/episodes/001/outcome"].rows if "TextLog:text" in row]
    assert "success" in outcome[0]["TextLog:text"][0] and outcome[0]["tick"] == steps[1]


@pytest.mark.slow
def test_a_200_step_metaworld_episode_writes_within_2_s(tmp_path):
    from mamba_policy.evaluate import ConstantChunkPolicy, rollout

    class Timed(RolloutRecorder):
        spent = 0.0

        def chunk(self, *a):
            t = time.perf_counter()
            super().chunk(*a)
            Timed.spent += time.perf_counter() - t

        def episode_end(self, record):
            t = time.perf_counter()
            super().episode_end(record)
            Timed.spent += time.perf_counter() - t

    t = time.perf_counter()
    rec = Timed(tmp_path / "e.rrd", TASK, n_obs_steps=2)
    opened = time.perf_counter() - t
    action = np.array([0.0, 0.3, 0.0, -1.0], np.float32)  # drives away from the drawer: never succeeds
    result, _ = rollout(ConstantChunkPolicy(action), TASK, 1, num_points=128, progress=False, viewer=rec)
    t = time.perf_counter()
    rec.close()
    spent = opened + Timed.spent + time.perf_counter() - t
    assert result.per_episode[0]["steps"] == 200 and not result.per_episode[0]["success"]
    assert spent <= 2.0, f"writing the episode took {spent:.2f} s"
    r = read_recording(tmp_path / "e.rrd")
    assert np.allclose(r["/episodes/000/plots/action"].column("Scalars:scalars"), [action] * 200)
    clouds = r["/episodes/000/cloud"].rows
    assert len(clouds) == 1 + 2 * 66  # the reset, then the two frames each of 66 more chunks show the policy
    assert all(0 < len(c["Points3D:positions"]) <= 128 for c in clouds)
    tcp = np.array([row["Scalars:scalars"][:3] for row in r["/episodes/000/plots/agent_pos"].rows])
    assert tcp[-1, 1] > tcp[0, 1] + 0.05  # the arm moved along +y as commanded
    assert r["/episodes/000/plots/success"].rows[0]["Scalars:scalars"] == [0.0]
