"""LeRobot's own async-inference policy server, serving `mobilevla_r1`:

    python -m lerobot_mobilevla.deploy.policy_server --host=127.0.0.1 --port=8080 --fps=10

Same flags as `python -m lerobot.async_inference.policy_server` (it is that server: nothing is copied). LeRobot
0.6.1's server neither imports plugins nor accepts a policy type outside its hard-coded `SUPPORTED_POLICIES`,
so this launcher, before starting it, (1) imports `lerobot_mobilevla` (registering the policy, its processor
steps and the sim robot), (2) adds `mobilevla_r1` to that list, (3) makes the server's image resize accept
depth maps in uint16 millimetres (what LeRobot's RealSense camera and our sim robot give; its bilinear
resize has no uint16 kernel), resizing them as float32 millimetres, and (4) sets the server's observation
similarity tolerance from `--obs_similarity_atol` (taken off argv before LeRobot's parser sees it; default
`DEFAULT_SIMILARITY_ATOL`). docs/upstream/lerobot-async-plugin-policies.patch is the same change for LeRobot
itself (there `obs_similarity_atol` is a `PolicyServerConfig` field). The client is LeRobot's unchanged (it
imports plugins):

    python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --robot.type=mobilevla_sim \
      --task="go to the yellow cylinder" --policy_type=mobilevla_r1 --pretrained_name_or_path=checkpoints/tiny_scenes_stop_sft \
      --policy_device=cpu --actions_per_chunk=5 --chunk_size_threshold=0.5 --aggregate_fn_name=latest_only --fps=10

Similarity (4): LeRobot 0.6.1's server skips an observation whose `observation.state` lies within norm 1 of the
last one it decided on (`helpers.observations_similar`, a joint-space test made for arms) unless the client's
queue is already empty. A mobile base's state (`vx, vy, wz` m/s, rad/s; height m) barely moves between steps and
says nothing about whether the scene changed, so with LeRobot's 1 every decision waited for an empty queue.
The default 0 skips nothing (`norm < 0` never holds; the server still skips an observation of a timestep it has
decided on), so a decision starts as soon as the client's queue falls to `--chunk_size_threshold`.
`--aggregate_fn_name=latest_only` on the client: chunks then overlap, and LeRobot's default `weighted_average`
(0.3 old + 0.7 new) would blend two action ids into a third.

A `mobilevla_r1` chunk is one decision held for `--policy.n_action_steps` control steps (the checkpoint's;
`--actions_per_chunk` cuts it shorter).
"""

from __future__ import annotations

import sys

import torch

POLICY_TYPE = "mobilevla_r1"
#: `--obs_similarity_atol`'s default: skip no observation for being "similar" (see the module docstring)
DEFAULT_SIMILARITY_ATOL = 0.0
SIMILARITY_FLAG = "--obs_similarity_atol"


def pop_similarity_atol(argv: list[str]) -> float:
    """Remove `--obs_similarity_atol=X` / `--obs_similarity_atol X` from argv (in place); X (>= 0) or the default."""
    value = None
    for i, arg in enumerate(argv):
        if arg == SIMILARITY_FLAG and i + 1 < len(argv):
            value = argv[i + 1]
            del argv[i:i + 2]
            break
        if arg.startswith(SIMILARITY_FLAG + "="):
            value = arg.split("=", 1)[1]
            del argv[i]
            break
    if value is None:
        return DEFAULT_SIMILARITY_ATOL
    try:
        atol = float(value)
    except ValueError:
        atol = float("nan")
    if not atol >= 0:
        raise SystemExit(f"{SIMILARITY_FLAG}: expected a norm >= 0 (0 skips nothing), got {value!r}")
    return atol


def register_with_lerobot_server(similarity_atol: float = DEFAULT_SIMILARITY_ATOL) -> None:
    """Steps (1)-(4) of the module docstring; idempotent."""
    import functools

    from lerobot.async_inference import constants, helpers, policy_server as lerobot_server

    import lerobot_mobilevla  # noqa: F401  (registers the policy, processors, envs and robots)

    if POLICY_TYPE not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append(POLICY_TYPE)  # the list policy_server.py imported by name
    # the name policy_server.py imported (its _obs_sanity_checks calls it with LeRobot's atol=1)
    lerobot_server.observations_similar = functools.partial(helpers.observations_similar, atol=similarity_atol)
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
    register_with_lerobot_server(pop_similarity_atol(sys.argv))
    from lerobot.async_inference.policy_server import serve

    serve()


if __name__ == "__main__":
    main()
