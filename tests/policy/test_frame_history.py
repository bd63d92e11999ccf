"""Past RGB frames (`--policy.num_frames`, `--policy.frame_stride`): the frames the policy reads in closed
loop (`FrameHistory` inside `select_action`) are the ones LeRobot's delta timestamps give it in training."""

from __future__ import annotations

import pytest
import torch
from test_policy_inputs import make_config, observation

from lerobot_mobilevla.policy import make_mobilevla_r1_pre_post_processors
from lerobot_mobilevla.policy.frame_history import FrameHistory
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

RGB = "observation.images.rgb"


def numbered(i: int, batch: int = 1) -> torch.Tensor:
    """A (B, 1, 1, 1) 'frame' whose value is its control step."""
    return torch.full((batch, 1, 1, 1), float(i))


def test_history_picks_every_stride_th_frame_and_repeats_the_first_at_the_start():
    history = FrameHistory(num_frames=3, stride=2)
    seen = []
    for i in range(7):
        history.push(numbered(i))
        seen.append(history.stacked().flatten().tolist())
    # by hand: t-4, t-2, t, clamped to step 0
    assert seen == [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 1, 3], [0, 2, 4], [1, 3, 5], [2, 4, 6]]
    assert len(history.frames) == 5  # (3 - 1) * 2 + 1 kept, no more
    history.clear()
    with pytest.raises(ValueError, match="no frame pushed since the episode started"):
        history.stacked()
    history.push(numbered(9))
    assert history.stacked().flatten().tolist() == [9, 9, 9]
    history.push(numbered(10, batch=2))
    assert history.stacked().shape == (2, 3, 1, 1, 1)  # a new batch size: new episodes
    history.push(numbered(11, batch=2))
    assert history.stacked()[0].flatten().tolist() == [10, 10, 11]


def test_bad_history_settings_and_frames_are_refused():
    with pytest.raises(ValueError, match="frame_stride=0: expected at least 1"):
        make_config(num_frames=2, frame_stride=0)
    with pytest.raises(ValueError, match=r"expected one frame per episode \(B, C, H, W\), got \(1, 2, 3, 4, 4\)"):
        FrameHistory(2, 1).push(torch.zeros(1, 2, 3, 4, 4))


def test_delta_indices_follow_the_stride():
    assert make_config().observation_delta_indices is None
    assert make_config(num_frames=3, frame_stride=10).observation_delta_indices == [-20, -10, 0]
    assert make_config(num_frames=2).observation_delta_indices == [-1, 0]


def test_closed_loop_history_equals_the_training_frames_of_a_real_dataset(cot_dataset):
    """Push an episode's frames one by one: at every step the stack equals what LeRobotDataset gives training
    with the policy's delta timestamps (clamped at the episode's start)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    cfg = make_config(num_frames=3, frame_stride=2)
    meta = LeRobotDatasetMetadata("local/tiny", root=cot_dataset)
    stacked = LeRobotDataset("local/tiny", root=cot_dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    single = LeRobotDataset("local/tiny", root=cot_dataset)
    for episode in range(meta.total_episodes):
        start, end = (int(meta.episodes[k][episode]) for k in ("dataset_from_index", "dataset_to_index"))
        history = FrameHistory(cfg.num_frames, cfg.frame_stride)
        for i in range(start, end):
            history.push(single[i][RGB].unsqueeze(0))
            closed_loop = history.stacked()[0]
            training = stacked[i][RGB]
            assert training.shape == closed_loop.shape == (3, 3, 32, 32)
            torch.testing.assert_close(closed_loop, training, atol=1e-6, rtol=0)
        assert not torch.equal(training[0], training[-1])  # random frames: the history is not one frame repeated


class RecordingPolicy(MobileVLAR1Policy):
    """The real policy recording the RGB frames each decision reads, its text fixed (a stop)."""

    seen: list[torch.Tensor] = []

    def generate_completions(self, batch, **overrides):
        type(self).seen.append(batch[self.config.resolved_rgb_key].clone())
        return ['<think>wait</think><answer>{"velocity": [0.0, 0.0, 0.0], "action": "stop"}</answer>'] * len(batch["task"])


def test_select_action_reads_the_past_frames_and_reset_forgets_them():
    cfg = make_config(num_frames=3, frame_stride=2, n_action_steps=2)
    policy = RecordingPolicy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    RecordingPolicy.seen = []
    for step in range(6):  # a new decision every 2 control steps; every step's frame joins the history
        obs = observation(batch=2)
        obs[RGB] = torch.full_like(obs[RGB], step / 10)
        policy.select_action(pre(obs))
    values = [frames[0, :, 0, 0, 0].tolist() for frames in RecordingPolicy.seen]
    assert [[round(v * 10) for v in row] for row in values] == [[0, 0, 0], [0, 0, 2], [0, 2, 4]]
    assert RecordingPolicy.seen[0].shape == (2, 3, 3, 32, 32)
    policy.reset()
    obs = observation(batch=2)
    obs[RGB] = torch.full_like(obs[RGB], 0.9)
    policy.select_action(pre(obs))
    assert [round(v * 10) for v in RecordingPolicy.seen[-1][1, :, 0, 0, 0].tolist()] == [9, 9, 9]


def test_the_network_reads_each_frame():
    """Changing only the oldest frame changes the training loss: the past frames reach the LLM."""
    policy = MobileVLAR1Policy(make_config(num_frames=2, frame_stride=1)).eval()
    pre, _ = make_mobilevla_r1_pre_post_processors(policy.config)
    batch = {**pre(observation(batch=1)), "action": torch.tensor([[0.5, 0.0, 0.1, 0.0]])}
    frames = torch.rand(1, 2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    changed = frames.clone()
    changed[:, 0] = 1.0 - changed[:, 0]
    with torch.no_grad():
        losses = [policy.forward({**batch, RGB: f})[0].item() for f in (frames, frames, changed)]
    assert losses[0] == losses[1] and losses[0] != pytest.approx(losses[2], abs=1e-6)
