# KubeRay RayCluster: a CPU head and an autoscaling GPU worker group.
# kubectl apply -f cluster/kuberay-raycluster.yaml
# Image: build one FROM rayproject/ray:2.60.0-py311-gpu with `pip install -e .` of this repo
# (see cluster/README.md); datasets and results on object storage (S3/GCS URIs).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: plcql-ray
spec:
  rayVersion: "2.60.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      dashboard-host: "127.0.0.1"   # reach it with kubectl port-forward, never a public service
      num-cpus: "4"
    template:
      spec:
        containers:
          - name: ray-head
            image: ghcr.io/your-org/plcql-ray:0.1.0
            ports:
              - containerPort: 6379
                name: gcs
              - containerPort: 8265
                name: dashboard
              - containerPort: 10001
                name: client
            env:
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: plcql-ray-auth, key: token}
            resources:
              limits: {cpu: "4", memory: 16Gi}
              requests: {cpu: "4", memory: 16Gi}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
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
                requests: {cpu: "4", memory: 24Gi, nvidia.com/gpu: "1"}
