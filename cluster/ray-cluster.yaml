# Ray cluster launcher example (AWS): a CPU head and autoscaling GPU workers.
# Start:   ray up cluster/ray-cluster.yaml
# Submit:  see cluster/README.md (ray job submit through a port-forwarded dashboard)
# Datasets and results live in object storage (s3://...), never on a node's disk.
cluster_name: plcql-ray
max_workers: 8
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # the driver, Ray Data reads and evaluation workers; no GPU
    resources: {}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: ami-0a0c8eebcdd6dcbd0   # Ubuntu 22.04 (us-west-2); pick a current one
      IamInstanceProfile:
        Name: plcql-ray-s3-access     # read datasets / write results on S3
  gpu_worker:
    # one PLCQL learner per GPU: --num-learners N --num-gpus-per-learner 1
    min_workers: 0
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: g5.xlarge          # 1x A10G, 4 vCPUs
      ImageId: ami-0a0c8eebcdd6dcbd0
      IamInstanceProfile:
        Name: plcql-ray-s3-access

head_node_type: head

file_mounts:
  # the project checkout, copied to every node (the package is installed from it below)
  /home/ubuntu/plcql_ray: .

setup_commands:
  - sudo apt-get update -y && sudo apt-get install -y python3.11 python3.11-venv
  - python3.11 -m venv ~/venv
  # the CUDA build of torch on GPU workers; any torch 2.13.x satisfies the package
  - ~/venv/bin/pip install -q torch==2.13.0
  - ~/venv/bin/pip install -q -e /home/ubuntu/plcql_ray
  - grep -q 'venv/bin' ~/.bashrc || echo 'export PATH=~/venv/bin:$PATH' >> ~/.bashrc

head_start_ray_commands:
  - ray stop
  # token authentication stays on (Ray 2.60's default for `ray start --head`);
  # the dashboard listens on localhost only: reach it through `ray dashboard` (SSH tunnel)
  - ulimit -n 65536; ~/venv/bin/ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; RAY_AUTH_MODE=token ~/venv/bin/ray start --address=$RAY_HEAD_IP:6379
