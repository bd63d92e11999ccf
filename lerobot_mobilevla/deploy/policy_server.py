"""LeRobot's own async-inference policy server, serving `mobilevla_r1`:

    python -m lerobot_mobilevla.deploy.policy_server --host=127.0.0.1 --port=8080 --fps=10

Same flags as `python -m lerobot.async_inference.policy_server` (it is that server: nothing is copied). LeRobot
0.6.1's server neither imports plugins nor accepts a policy type outside its hard-coded `SUPPORTED_POLICIES`,
so this launcher, before starting it, (1) imports `lerobot_mobilevla` (registering the policy, its processor
steps and the sim robot), (2) adds `mobilevla_r1` to that list, and (3) makes the server's image resize accept
depth maps in uint16 millimetres (what LeRobot's RealSense camera and our sim robot give; its bilinear
resize has no uint16 kernel), resizing them as float32 millimetres. docs/upstream/lerobot-async-plugin-policies.patch
is the same change for LeRobot itself. The client is LeRobot's unchanged (it imports plugins):

    python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --robot.type=mobilevla_sim \
      --task="go to the yellow cylinder" --policy_type=mobilevla_r1 --pretrained_name_or_path=checkpoints/tiny_scenes_stop_sft \
      --policy_device=cpu --actions_per_chunk=5 --chunk_size_threshold=0.5 --fps=10

A `mobilevla_r1` chunk is one decision held for `--policy.n_action_steps` control steps (the checkpoint's;
`--actions_per_chunk` cuts it shorter).
"""

from __future__ import annotations

import torch

POLICY_TYPE = "mobilevla_r1"


def register_with_lerobot_server() -> None:
    """Steps (1)-(3) of the module docstring; idempotent."""
    import lerobot_mobilevla  # noqa: F401  (registers the policy, processors, envs and robots)
    from lerobot.async_inference import constants, helpers

    if POLICY_TYPE not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append(POLICY_TYPE)  # the list policy_server.py imported by name
    resize = helpers.resize_robot_observation_image
    if getattr(resize, "accepts_uint16_depth", False):
        return

    def resize_any_dtype(image: torch.Tensor, resize_dims: tuple[int, int, int]) -> torch.Tensor:
        """LeRobot's resize, with a non-uint8 map (uint16 depth) resized in float32 (its own unit kept)."""
        if image.dtype not in (torch.uint8, torch.float16, torch.float32, torch.float64):
            image = image.float()
        return resize(image, resize_dims)

    resize_any_dtype.accepts_uint16_depth = True
    helpers.resize_robot_observation_image = resize_any_dtype


def main() -> None:
    register_with_lerobot_server()
    from lerobot.async_inference.policy_server import serve

    serve()


if __name__ == "__main__":
    main()
