# Ray cluster launcher (ray up deploy/cluster.yaml): one GPU learner node (the head)
# and N CPU rollout nodes. Fill in the provider for your cloud; the image must hold
# this project installed (`pip install torch==2.13.0 && pip install -c
# constraints.txt .`), since jobs ship only the working directory (no runtime_env pip).
#
# Token authentication (Ray >= 2.61 has it on for every cluster): one token, made
# once on the machine you run `ray up` from, copied to every node before `ray start`:
#   mkdir -p ~/.rfp && python -c "import secrets; print(secrets.token_hex(32))" \
#     > ~/.rfp/ray_token && chmod 600 ~/.rfp/ray_token
# The W&B key goes to the head only (the learner is the only process that logs),
# after `ray up`, into the file configs/cluster.yaml names in wandb.api_key_file:
#   ray rsync-up deploy/cluster.yaml ~/.rfp/wandb_api_key /home/ubuntu/.rfp/wandb_api_key
# Clients (submit.sh, ray job ..., the dashboard) use the same token file:
#   export RAY_AUTH_TOKEN_PATH=~/.rfp/ray_token
cluster_name: rfp
max_workers: 8
provider:
  type: aws
  region: eu-central-1
docker:
  image: your-registry/rfp:latest
  container_name: rfp
auth:
  ssh_user: ubuntu
# Copied to every node (head and workers) before the start commands run.
file_mounts:
  /home/ubuntu/.rfp/ray_token: ~/.rfp/ray_token
head_node_type: learner_gpu
available_node_types:
  learner_gpu:
    # The head runs the learner (train.device=cuda) and the evaluator actor.
    node_config:
      InstanceType: g5.2xlarge
    resources: {"CPU": 8, "GPU": 1}
    min_workers: 0
    max_workers: 0
  rollout_cpu:
    # Rollout actors take 1 CPU each; size from `rfp bench` (deploy/README.md).
    node_config:
      InstanceType: c7i.8xlarge
    resources: {"CPU": 32}
    min_workers: 1
    max_workers: 8
head_start_ray_commands:
  - ray stop
  - >-
    chmod 600 ~/.rfp/ray_token &&
    RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$HOME/.rfp/ray_token
    ray start --head --port=6379 --dashboard-host=127.0.0.1
    --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - >-
    chmod 600 ~/.rfp/ray_token &&
    RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$HOME/.rfp/ray_token
    ray start --address=$RAY_HEAD_IP:6379
