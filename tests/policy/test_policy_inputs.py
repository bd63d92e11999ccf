"""The policy's contracts on its inputs and outputs, in process on the tiny preset (no CLI)."""

from __future__ import annotations

import math

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, DEFAULT_LIMITS
from lerobot_mobilevla.policy import MobileVLAR1Config, make_mobilevla_r1_pre_post_processors
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

H = W = 32


def make_config(**overrides) -> MobileVLAR1Config:
    cfg = MobileVLAR1Config(device="cpu", push_to_hub=False, **overrides)
    cfg.input_features = {
        "observation.images.rgb": PolicyFeature(type=FeatureType.VISUAL, shape=(3, H, W)),
        "observation.images.depth": PolicyFeature(type=FeatureType.VISUAL, shape=(1, H, W)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
    }
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))}
    return cfg


def observation(batch: int = 2, depth_mm: float = 2000.0) -> dict:
    return {
        "observation.images.rgb": torch.rand(batch, 3, H, W),
        "observation.images.depth": torch.full((batch, 1, H, W), depth_mm),
        "observation.state": torch.zeros(batch, 5),
        "task": ["go to the red cube"] * batch,
    }


@pytest.fixture(scope="module")
def policy_and_pre():
    cfg = make_config()
    policy = MobileVLAR1Policy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    return policy, pre


def test_defaults_are_the_tiny_offline_preset():
    cfg = make_config()
    assert cfg.preset == "tiny" and cfg.use_lora is False and cfg.model["num_points"] > 0
    assert list(cfg.actions) == list(DEFAULT_ACTIONS)
    paper = MobileVLAR1Config(device="cpu", preset="paper")
    assert paper.use_lora is True and paper.lora_r == 16 and paper.lora_alpha == 32 and paper.lora_dropout == 0.05
    assert paper.model["llm"]["hidden_size"] == 4096  # Llama-3-8B
    with pytest.raises(ValueError, match="preset"):
        MobileVLAR1Config(device="cpu", preset="huge")


def test_depth_in_mm_becomes_metres_and_nan_means_no_return(policy_and_pre):
    _, pre = policy_and_pre
    obs = observation(depth_mm=1500.0)
    obs["observation.images.depth"][0, 0, :4] = float("nan")
    out = pre(obs)
    depth = out["observation.images.depth"]
    assert torch.isfinite(depth).all()
    assert depth[0, 0, :4].eq(0).all() and depth[0, 0, 10:].allclose(torch.tensor(1.5))
    points = out["observation.points"]
    assert points.shape == (2, make_config().model["num_points"], 3) and torch.isfinite(points).all()
    # the camera looks along +x: a flat wall 1.5 m away is 1.5 m ahead
    assert points[1, :, 0].allclose(torch.tensor(1.5), atol=1e-4)


def test_select_action_is_finite_and_in_limits_and_keeps_reasoning(policy_and_pre):
    policy, pre = policy_and_pre
    policy.reset()
    action = policy.select_action(pre(observation()))
    assert action.shape == (2, 4) and torch.isfinite(action).all()
    assert (action[:, :3].abs() <= torch.tensor(DEFAULT_LIMITS.as_array(), dtype=torch.float32) + 1e-6).all()
    assert all(0 <= a < len(DEFAULT_ACTIONS) for a in action[:, 3].tolist())
    assert len(policy.last_reasoning) == 2


class ScriptedTextPolicy(MobileVLAR1Policy):
    """The real policy with its text generation replaced by fixed strings, to test command holding."""

    texts: list[str] = []
    calls = 0

    def generate_completions(self, batch, **overrides):
        type(self).calls += 1
        return list(self.texts)


def test_commands_are_held_for_n_action_steps_and_primitive_durations():
    cfg = make_config(n_action_steps=3, control_fps=10.0)
    policy = ScriptedTextPolicy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    batch = pre(observation(batch=2))
    ScriptedTextPolicy.texts = [
        '<think>ahead</think><answer>{"velocity": [0.4, 0.0, 0.0], "action": "move"}</answer>',
        "The next action is turn left 30 degree.",  # NaVILA: pi/6 rad/s for 1.0 s = 10 control steps
    ]
    ScriptedTextPolicy.calls = 0
    actions = [policy.select_action(batch) for _ in range(10)]
    # a decision at steps 0, 3, 6, 9 (row 0 runs out every 3 steps); row 1 holds its turn for 10 steps
    assert ScriptedTextPolicy.calls == 4
    assert all(a[1, 2].item() == pytest.approx(math.pi / 6) for a in actions)
    assert actions[0][0, :3].tolist() == pytest.approx([0.4, 0.0, 0.0])
    policy.reset()
    policy.select_action(batch)
    assert ScriptedTextPolicy.calls == 5  # reset clears the held commands


def test_untrusted_output_never_reaches_the_env_unsafe():
    cfg = make_config()
    policy = ScriptedTextPolicy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    ScriptedTextPolicy.texts = [
        '<think>x</think><answer>{"velocity": [NaN, 1e308, -9], "action": "move"}</answer>',
        '<think>x</think><answer>{"velocity": [9, -9, 9], "action": "dance"}</answer>',
    ]
    action = policy.select_action(pre(observation()))
    assert action[0].tolist() == [0.0, 0.0, 0.0, float(DEFAULT_ACTIONS.index("stop"))]
    assert action[1].tolist() == [1.0, -0.5, 1.5, float(DEFAULT_ACTIONS.index("dance"))]


class QueuedTextPolicy(MobileVLAR1Policy):
    """The real policy whose generations come from a queue of text lists, one list per call; each call records
    the rows' instructions it was asked for."""

    queue: list[list[str]] = []
    asked: list[list[str]] = []

    def generate_completions(self, batch, **overrides):
        type(self).asked.append(list(batch["task"]))
        return list(type(self).queue.pop(0))


MOVE = '<think>ahead</think><answer>{"velocity": [0.4, 0.0, 0.0], "action": "move"}</answer>'


def test_an_unparsable_answer_is_sampled_again_for_its_row_only_then_safe_stop():
    cfg = make_config(do_sample=True, answer_retries=2)
    policy = QueuedTextPolicy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    batch = pre(observation(batch=3))
    batch["task"] = ["go to the red cube", "crawl under the bar", "go through the gate"]
    QueuedTextPolicy.asked = []
    QueuedTextPolicy.queue = [["I am pass oversing onto", MOVE, "[0.0,3, 0.0, 0.23]"], [MOVE, "no answer"], ["still none"]]
    action = policy.select_action(batch)
    # the first retry asks for rows 0 and 2 only; the second for row 2, which never parses
    assert QueuedTextPolicy.asked[1:] == [["go to the red cube", "go through the gate"], ["go through the gate"]]
    assert policy.last_attempts == [2, 1, 3]
    assert action[0].tolist() == pytest.approx([0.4, 0.0, 0.0, float(DEFAULT_ACTIONS.index("move"))])
    assert action[2].tolist() == [0.0, 0.0, 0.0, float(DEFAULT_ACTIONS.index("stop"))]
    assert policy.last_reasoning[0] == MOVE and policy.last_reasoning[2] == "still none"


def test_answer_retries_with_the_real_untrained_model_end_in_the_safe_stop():
    """The random tiny LLM almost never writes a parsable answer: each row is generated 1 + 2 times, and a row
    that parsed on the way keeps what it parsed."""
    cfg = make_config(do_sample=True, answer_retries=2, max_new_tokens=8)
    policy = MobileVLAR1Policy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    action = policy.select_action(pre(observation()))
    for row, (attempts, parsed) in enumerate(zip(policy.last_attempts, policy.last_decisions, strict=True)):
        assert attempts == 3 or (parsed.ok and attempts <= 3)
        if not parsed.ok:
            assert action[row].tolist() == [0.0, 0.0, 0.0, float(DEFAULT_ACTIONS.index("stop"))]


def test_sampling_seed_gives_the_policy_its_own_stream_apart_from_torchs_global_one():
    pre = make_mobilevla_r1_pre_post_processors(make_config())[0]
    batch = pre(observation())

    def sample(seed, global_seed):
        cfg = make_config(do_sample=True, max_new_tokens=12, sampling_seed=seed)
        torch.manual_seed(0)
        policy = MobileVLAR1Policy(cfg)  # the same random weights for every call
        torch.manual_seed(global_seed)
        return policy.generate_completions(batch), torch.rand(1).item()

    first, after_first = sample(seed=7, global_seed=1)
    again, after_again = sample(seed=7, global_seed=2)
    other, _ = sample(seed=8, global_seed=1)
    global_only, _ = sample(seed=None, global_seed=1)
    assert first == again  # the global seed does not touch the policy's stream
    assert after_first != after_again and first != other and first != global_only
    torch.manual_seed(1)
    assert after_first == torch.rand(1).item()  # sampling with its own stream left the global one untouched


def test_answer_retries_need_sampling():
    with pytest.raises(ValueError, match=r"--policy.answer_retries=2 needs --policy.do_sample=true"):
        make_config(answer_retries=2)
    with pytest.raises(ValueError, match=r"--policy.answer_retries=-1: expected >= 0"):
        make_config(answer_retries=-1, do_sample=True)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b.__setitem__("task", ["", "go"]), r"batch\['task'\]\[0\]: expected a non-empty instruction"),
        (lambda b: b.__setitem__("observation.images.rgb", torch.rand(2, 4, H, W)), r"'observation.images.rgb': expected \(B, 3, H, W\)"),
        (lambda b: b.__setitem__("action", torch.zeros(2, 3)), r"batch\['action'\]: expected \(B, 4\)"),
    ],
)
def test_bad_training_batches_name_the_key_and_expected_form(policy_and_pre, mutate, message):
    policy, pre = policy_and_pre
    batch = pre(observation())
    batch["action"] = torch.tensor([[0.5, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.float32)
    mutate(batch)
    with pytest.raises(ValueError, match=message):
        policy.forward(batch)


def test_depth_of_the_wrong_shape_is_refused_by_the_processor(policy_and_pre):
    _, pre = policy_and_pre
    obs = observation()
    obs["observation.images.depth"] = torch.rand(2, 3, H, W)
    with pytest.raises(Exception, match=r"observation.images.depth.*expected a depth map \(B, 1, H, W\)"):
        pre(obs)


def test_config_refuses_wrong_features():
    cfg = make_config()
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    with pytest.raises(ValueError, match=r"outputs 'action' = \[vx"):
        cfg.validate_features()
    cfg = make_config(depth_key="observation.images.rgb")
    with pytest.raises(ValueError, match=r"must be a depth map of shape \(1, H, W\)"):
        cfg.validate_features()


def _perturbed(policy: MobileVLAR1Policy, seed: int = 1) -> MobileVLAR1Policy:
    """Every trainable weight moved off its init (LoRA's B starts at zero), so a lost tensor shows in the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return policy.eval()


@pytest.mark.parametrize("overrides", [
    {"use_lora": True},  # peft's LoRA and trainable vocabulary rows in the LLM
    {"model_overrides": {"vision_tower_type": "efficientnet_lite0", "efficientnet": {"trainable_blocks": 2}},
     "freeze_vision_tower": False},  # the pretrained RGB tower with its last blocks trained
], ids=["lora", "efficientnet"])
def test_lerobot_save_and_from_pretrained_give_the_same_network(tmp_path, overrides):
    """The one checkpoint format: LeRobot's `save_pretrained` / `from_pretrained` rebuild the network (config,
    adapter, tower) and its weights; the reloaded policy's logits equal the saved one's."""
    torch.manual_seed(0)
    policy = _perturbed(MobileVLAR1Policy(make_config(**overrides)))
    policy.save_pretrained(tmp_path)
    again = MobileVLAR1Policy.from_pretrained(tmp_path).eval()
    batch = make_mobilevla_r1_pre_post_processors(policy.config)[0](observation(batch=1))  # depth -> points
    inputs = policy.model_inputs(batch)
    ids, mask = policy.prompt_inputs(batch["task"])
    with torch.no_grad():
        torch.testing.assert_close(again.model(input_ids=ids, attention_mask=mask, **inputs).logits,
                                   policy.model(input_ids=ids, attention_mask=mask, **inputs).logits)
