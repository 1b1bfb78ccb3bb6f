# KubeRay RayJob: one GPU learner (head) and N CPU rollout workers, with Ray token
# authentication (Ray 2.61 has it on for every cluster) and no secret in the job.
# Written for KubeRay v1.3 or newer (ray.io/v1 RayJob with submitterPodTemplate).
#
#   kubectl create secret generic rfp-ray-token \
#     --from-literal=auth_token="$(python -c 'import secrets; print(secrets.token_hex(32))')"
#   kubectl create secret generic wandb --from-literal=api-key=YOUR_KEY
#   kubectl apply -f deploy/rayjob.yaml
#
# The token reaches every Ray container (head, workers, and the submitter pod that
# runs `ray job submit`) as RAY_AUTH_TOKEN from the Secret, with RAY_AUTH_MODE=token.
# (KubeRay v1.5.1 and newer can generate the token itself: rayClusterSpec.authOptions
# {mode: token} instead of the env entries below.) The W&B key is in the head's
# environment only, from its own Secret: the job's runtime env stays empty.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: rfp-train
spec:
  entrypoint: python -m learner train --config deploy/configs/cluster.yaml
  shutdownAfterJobFinishes: true
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: submitter
          image: your-registry/rfp:latest
          env:
            - {name: RAY_AUTH_MODE, value: token}
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef: {name: rfp-ray-token, key: auth_token}
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "8"
      template:
        spec:
          containers:
            - name: learner
              image: your-registry/rfp:latest  # project installed, workdir /app
              workingDir: /app
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: rfp-ray-token, key: auth_token}
                - name: WANDB_API_KEY
                  valueFrom:
                    secretKeyRef: {name: wandb, key: api-key}
              resources:
                limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: 1}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: models, mountPath: /models}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: rfp-data}
            - name: models
              persistentVolumeClaim: {claimName: rfp-models}
    workerGroupSpecs:
      - groupName: rollout
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams:
          num-cpus: "16"
        template:
          spec:
            containers:
              - name: rollout
                image: your-registry/rfp:latest
                workingDir: /app
                env:
                  - {name: RAY_AUTH_MODE, value: token}
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef: {name: rfp-ray-token, key: auth_token}
                resources:
                  limits: {cpu: "16", memory: 16Gi}
