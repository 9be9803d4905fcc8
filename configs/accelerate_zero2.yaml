# accelerate launch --config_file configs/accelerate_zero2.yaml -m vlm2vla_lab.cli finetune ...
# One machine, NUM_PROCESSES GPUs (override with --num_processes), DeepSpeed ZeRO-2 from deepspeed_zero2.json.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: configs/deepspeed_zero2.json
  zero3_init_flag: false
machine_rank: 0
main_training_function: main
num_machines: 1
num_processes: 8
rdzv_backend: static
same_network: true
use_cpu: false
