# KubeRay RayJob: a cluster for one training run, deleted when it finishes.
# kubectl apply -f cluster/kuberay-rayjob.yaml
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: plcql-train
spec:
  entrypoint: >-
    python -m plcql_ray.train
    --dataset s3://your-bucket/plcql/datasets/mpe-spread/random
    --num-learners 2 --num-gpus-per-learner 1
    --output /tmp/plcql-results/spread-random
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  runtimeEnvYAML: |
    env_vars:
      RAY_DATA_DISABLE_PROGRESS_BARS: "1"
  rayClusterSpec:
    rayVersion: "2.60.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "127.0.0.1"
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/your-org/plcql-ray:0.1.0
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: plcql-ray-auth, key: token}
              resources:
                limits: {cpu: "4", memory: 16Gi}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 2
        minReplicas: 2
        maxReplicas: 2
        rayStartParams:
          num-gpus: "1"
        template:
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/your-org/plcql-ray:0.1.0
                env:
                  - name: RAY_AUTH_MODE
                    value: token
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef: {name: plcql-ray-auth, key: token}
                resources:
                  limits: {cpu: "4", memory: 24Gi, nvidia.com/gpu: "1"}
