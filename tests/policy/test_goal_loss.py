"""The auxiliary goal-geometry loss: targets, the frame-index lookup from a real expert dataset, the loss
arithmetic and gradients, the clear error without targets, and the tokens_per_image override."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_policy_inputs import make_config, observation

from lerobot_mobilevla.data.frame_column import FrameColumn
from lerobot_mobilevla.policy import make_mobilevla_r1_pre_post_processors
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy, goal_regression_target


def test_goal_target_is_scaled_distance_and_bearing_on_the_unit_circle():
    goal = torch.tensor([[2.5, 0.0], [5.0, math.pi / 2], [10.0, -math.pi]])
    expected = torch.tensor([[0.5, 0.0, 1.0], [1.0, 1.0, 0.0], [2.0, 0.0, -1.0]])
    assert torch.allclose(goal_regression_target(goal), expected, atol=1e-6)


@pytest.fixture(scope="module")
def expert_dataset(tmp_path_factory):
    """Two real expert episodes of go_to written by our generator's frame function, with their facts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout
    from lerobot_mobilevla.envs.generate_dataset import dataset_features, expert_frame

    root = tmp_path_factory.mktemp("goal") / "ds"
    env = MobileVLAEnv(task="go_to", image_size=32, num_points=64)
    dataset = LeRobotDataset.create("local/goal", fps=10, features=dataset_features(env), root=root, use_videos=True)
    facts = []
    for seed in (0, 1):
        for rec in list(expert_rollout(env, seed))[:6]:
            dataset.add_frame(expert_frame(rec, env.task_description))
            facts.append((rec.facts["goal_distance"], math.radians(rec.facts["goal_bearing_deg"])))
        dataset.save_episode()
    dataset.finalize()
    env.close()
    return root, np.array(facts, dtype=np.float32)


def test_frame_column_reads_the_expert_goal_by_global_index(expert_dataset):
    root, facts = expert_dataset
    column = FrameColumn(root, "expert.goal")
    got = column.lookup(torch.tensor([0, 5, 6, 11]))
    assert got.shape == (4, 2)
    np.testing.assert_allclose(got.numpy(), facts[[0, 5, 6, 11]], rtol=1e-6)
    assert (got[:, 0] > 0.5).all()  # distances in metres, not scaled
    with pytest.raises(KeyError, match="frame index 12 has no 'expert.goal'"):
        column.lookup(torch.tensor([12]))
    with pytest.raises(ValueError, match=r"file-000.parquet: has no column 'not.there'"):
        FrameColumn(root, "not.there")


def test_goal_loss_adds_to_the_ce_and_trains_the_head_and_the_llm():
    torch.manual_seed(0)
    cfg = make_config(goal_loss_weight=2.0)
    policy = MobileVLAR1Policy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    batch = pre(observation())
    batch["action"] = torch.tensor([[0.5, 0, 0.2, 0], [0, 0, 0, 1]], dtype=torch.float32)
    batch["expert.goal"] = torch.tensor([[3.0, 0.4], [1.0, -0.2]])
    policy.train()
    loss, logs = policy.forward(batch)
    assert logs["goal_loss"] > 0
    assert math.isclose(logs["loss"], logs["ce_loss"] + 2.0 * logs["goal_loss"], rel_tol=1e-5)
    loss.backward()
    assert policy.goal_head[0].weight.grad.abs().sum() > 0
    assert policy.model.mm_projector[0].weight.grad.abs().sum() > 0  # reaches the visual path through the LLM

    # without the column: a clear error naming the key and the way out
    del batch["expert.goal"]
    with pytest.raises(ValueError, match=r"needs batch\['expert.goal'\] as \(B, 2\).*goal_loss_weight=0"):
        policy.forward(batch)


def test_goal_head_layer_reads_a_lower_state_and_is_checked():
    """With layer -2 the goal loss's gradient (weight 2 minus weight 1) is zero on the top layer, not below."""
    torch.manual_seed(0)
    cfg = make_config(goal_loss_weight=1.0, goal_head_layer=-2)
    policy = MobileVLAR1Policy(cfg)
    pre, _ = make_mobilevla_r1_pre_post_processors(cfg)
    batch = pre(observation())
    batch["action"] = torch.tensor([[0.5, 0, 0.2, 0], [0, 0, 0, 1]], dtype=torch.float32)
    batch["expert.goal"] = torch.tensor([[3.0, 0.4], [1.0, -0.2]])
    layers = policy.model.llm.model.layers
    grads = []
    for weight in (1.0, 2.0):
        policy.zero_grad()
        policy.config.goal_loss_weight = weight
        policy.forward(batch)[0].backward()
        grads.append([layers[i].mlp.down_proj.weight.grad.clone() for i in (0, -1)])
    assert torch.allclose(grads[1][1], grads[0][1], atol=1e-7)  # top layer: CE only
    assert not torch.allclose(grads[1][0], grads[0][0], atol=1e-7)  # first layer: CE + goal loss
    with pytest.raises(ValueError, match=r"goal_head_layer=9: the LLM has 3 layers, so expected -4..3"):
        make_config(goal_loss_weight=1.0, goal_head_layer=9)


def test_a_training_dataset_without_the_goal_column_is_refused_at_once(cot_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/tiny", root=cot_dataset)
    with pytest.raises(ValueError, match=rf"needs the training dataset's 'expert.goal' column.*{cot_dataset}.*goal_loss_weight=0"):
        MobileVLAR1Policy(make_config(goal_loss_weight=1.0), dataset_meta=meta)
    assert MobileVLAR1Policy(make_config(), dataset_meta=meta).goal_head is None  # off: any dataset trains


def test_off_by_default_no_head_and_plain_ce():
    policy = MobileVLAR1Policy(make_config())
    assert policy.goal_head is None
    assert not any(k.startswith("goal_head") for k in policy.state_dict())


def test_tokens_per_image_override_and_conflict():
    policy = MobileVLAR1Policy(make_config(model_overrides={"tokens_per_image": 16}))
    assert policy.model.config.tokens_per_image == 16
    assert policy.prompt_text("go").count("<image>") == 16
    with pytest.raises(ValueError, match="model_overrides tokens_per_image=9 differs from the network's tokens_per_image=16"):
        make_config(model_overrides={"tokens_per_image": 9}, model=policy.config.model)
    with pytest.raises(ValueError, match="perfect square"):
        make_config(model_overrides={"tokens_per_image": 5})
    # the field of configs saved before issue 43 is folded into model_overrides (its one home) and saved as null
    old = make_config(tokens_per_image=16, model_overrides={"vision": {"patch_size": 8}})
    assert old.tokens_per_image is None and old.model_overrides == {"vision": {"patch_size": 8}, "tokens_per_image": 16}
    assert old.model["tokens_per_image"] == 16
