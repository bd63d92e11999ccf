# accelerate launch --config_file policy_configs/accelerate/fsdp_paper_bf16.yaml $(which lerobot-train) --policy.type=mobilevla_r1 ...
# The paper preset's SFT on one node of 8 GPUs: FSDP full sharding of every weight (frozen ones too), bf16.
# Memory per GPU and why GRPO stays on plain DDP: README.md next to this file. Not yet run on GPUs.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
fsdp_config:
  fsdp_version: 1
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: LlamaDecoderLayer,SiglipEncoderLayer
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_forward_prefetch: false
  fsdp_use_orig_params: true          # LoRA: frozen base weights and trainable adapters share wrapped units
  fsdp_sync_module_states: true
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_state_dict_type: FULL_STATE_DICT  # lerobot-train gathers it on every rank, rank 0 writes
  fsdp_activation_checkpointing: true
