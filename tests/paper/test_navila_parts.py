"""The parts of the paper preset that need no CLI: NaVILA's `mlp_downsample` on a hand-built grid, the load
report's refusal of a checkpoint that does not fit, NaVILA's frame sampling, and target truncation."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from lerobot_mobilevla.model.projector import DownSampleBlock, MLPDownsampleProjector, downsampled_tokens


def test_downsample_block_pads_an_odd_grid_and_orders_tokens_column_pair_major():
    """3x3 grid p0..p8 (row-major, p_i = [i, 10 + i]): padded to 4x4 with zeros, 4 tokens; token k = b * 2 + a
    for row pair a and column pair b, each concat(p[2a,2b], p[2a,2b+1], p[2a+1,2b], p[2a+1,2b+1])."""
    grid = torch.tensor([[float(i), 10.0 + i] for i in range(9)]).unsqueeze(0)  # (1, 9, C=2)
    out = DownSampleBlock()(grid)
    assert out.shape == (1, 4, 8)

    def p(i):  # patch i, or the zero padding
        return [float(i), 10.0 + i] if i is not None else [0.0, 0.0]

    expected = [
        p(0) + p(1) + p(3) + p(4),          # a=0, b=0
        p(6) + p(7) + p(None) + p(None),    # a=1, b=0: the padded row
        p(2) + p(None) + p(5) + p(None),    # a=0, b=1: the padded column
        p(8) + p(None) + p(None) + p(None),  # a=1, b=1
    ]
    assert out[0].tolist() == expected
    assert downsampled_tokens(27 * 27) == 196 and downsampled_tokens(9) == 4


def test_mlp_downsample_keeps_navilas_tensor_names_and_merges_frames_separately():
    projector = MLPDownsampleProjector(in_features=2, out_features=5, grid_tokens=9)
    assert sorted(projector.state_dict()) == ["layers.1.bias", "layers.1.weight", "layers.2.bias", "layers.2.weight",
                                              "layers.4.bias", "layers.4.weight"]
    frames = torch.randn(2, 3 * 9, 2)  # B=2, T=3 frames of a 3x3 grid
    out = projector(frames)
    assert out.shape == (2, 3 * 4, 5)
    torch.testing.assert_close(out[:, 4:8], projector(frames[:, 9:18]))  # frame 1 alone gives the same tokens


def test_a_checkpoint_that_does_not_fit_is_an_error_naming_the_tensors(mini_checkpoints, tmp_path):
    from safetensors.torch import load_file, save_file

    from lerobot_mobilevla.model import paper
    from lerobot_mobilevla.model.vla import MobileVLAModel

    navila, depth = mini_checkpoints
    broken = tmp_path / "navila"
    shutil.copytree(navila, broken)
    tensors = load_file(str(broken / "mm_projector" / "model.safetensors"))
    tensors["layers.4.bias"] = torch.zeros(3, dtype=torch.bfloat16)  # wrong shape
    del tensors["layers.1.bias"]  # missing
    save_file(tensors, str(broken / "mm_projector" / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(ValueError, match=r"mm_projector: missing layers\.1\.bias.*mm_projector: mismatched layers\.4\.bias"):
        MobileVLAModel.from_navila(paper(), str(broken), str(depth))
    model, report = MobileVLAModel.from_navila(paper(), str(broken), str(depth), allow_partial=True)
    assert report.sources["mm_projector"]["missing"] == ["layers.1.bias"]
    assert report.sources["llm"]["missing"] == [] and len(report.sources["llm"]["loaded"]) > 0
    saved = load_file(str(navila / "mm_projector" / "model.safetensors"))
    torch.testing.assert_close(model.mm_projector.layers[2].weight, saved["layers.2.weight"].float())


def test_navila_root_config_is_checked(mini_checkpoints, tmp_path):
    from lerobot_mobilevla.model import paper
    from lerobot_mobilevla.model.navila import navila_network

    navila, depth = mini_checkpoints
    network = navila_network(paper(), navila, depth)
    assert (network.projector_type, network.vision_select_layer, network.tokens_per_image) == ("mlp_downsample", -2, 9)
    assert network.llm["hidden_size"] == 64 and network.image_size == 70 and network.depth_size == 112
    broken = tmp_path / "navila"
    shutil.copytree(navila, broken)
    root = json.loads((broken / "config.json").read_text())
    root["mm_vision_select_feature"] = "patch"
    (broken / "config.json").write_text(json.dumps(root))
    with pytest.raises(ValueError, match="mm_vision_select_feature='patch'"):
        navila_network(paper(), broken, depth)


def test_navila_frame_sampling():
    from lerobot_mobilevla.policy.prompt_recipes import navila_frame_indices

    assert navila_frame_indices(100, 8) == [0, 14, 28, 42, 56, 70, 84, 99]  # int(k * 99 / 7), k < 7, then the last
    assert navila_frame_indices(3, 8) == [-5, -4, -3, -2, -1, 0, 1, 2]  # 5 black frames in front
    assert navila_frame_indices(1, 1) == [0]


def test_an_over_long_cot_is_cut_inside_think_and_keeps_the_answer():
    from lerobot_mobilevla.model.tokenizer import decode_completions, fit_target_ids, load_tiny_tokenizer

    tok = load_tiny_tokenizer()
    text = "<think>" + "the cube is ahead and I walk on. " * 30 + "</think><answer>{\"velocity\": [0.5, 0, 0], \"action\": \"move\"}</answer>"
    ids = tok(text, add_special_tokens=False).input_ids
    cut = fit_target_ids(ids, 40, tok.convert_tokens_to_ids("</think>"))
    assert len(cut) == 40 and len(ids) > 40
    decoded = decode_completions(tok, torch.tensor([cut]))[0]
    assert decoded.startswith("<think>the cube") and decoded.endswith("</think><answer>{\"velocity\": [0.5, 0, 0], \"action\": \"move\"}</answer>")
    assert fit_target_ids(ids[:10], 40, 5) == ids[:10]


def test_training_history_is_navilas_frames_of_the_episode_so_far(tmp_path):
    """`EpisodeFrames` on a real LeRobotDataset: frame 4 of episode 1 sees 3 black frames, then its episode's
    frames 0..3, then itself (from the batch); frames of episode 0 never leak in."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from policy.conftest import write_dataset

    from lerobot_mobilevla.data.episode_frames import EpisodeFrames

    dataset = LeRobotDataset("local/tiny", root=write_dataset(tmp_path / "ds", with_cot=False, depth=False))
    key = "observation.images.rgb"
    frames = EpisodeFrames(dataset.meta, key)
    current = torch.rand(1, *dataset[10][key].shape)
    history = frames.history(torch.tensor([10]), current, num_frames=8)  # episode 1 starts at index 6
    assert history.shape == (1, 8, *current.shape[1:])
    assert not history[0, :3].any()
    for slot, index in zip(range(3, 7), range(6, 10), strict=True):
        torch.testing.assert_close(history[0, slot], dataset[index][key])
    torch.testing.assert_close(history[0, 7], current[0])


def test_cot_length_distribution_of_a_dataset(tmp_path, mini_checkpoints):
    """`python -m lerobot_mobilevla.data.cot_lengths` on a LeRobotDataset with CoT rows, NaVILA's tokenizer."""
    from policy.conftest import write_dataset
    from transformers import AutoTokenizer

    from lerobot_mobilevla.data.cot_lengths import cot_texts, length_summary

    root = write_dataset(tmp_path / "ds", with_cot=True, episodes=2, frames=3, depth=False)
    texts = cot_texts(root)
    assert {k: len(v) for k, v in texts.items()} == {"cot_step": 6, "cot_episode": 2}
    tokenizer = AutoTokenizer.from_pretrained(mini_checkpoints[0], subfolder="llm")
    summary = length_summary(tokenizer, texts)
    step = summary["cot_step"]
    expected = [len(tokenizer(t, add_special_tokens=False).input_ids) + 1 for t in texts["cot_step"]]
    assert (step["rows"], step["min"], step["max"]) == (6, min(expected), max(expected))
