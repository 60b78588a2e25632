# SILICA on Kubernetes: a Deployment of stateless GPU replicas. Apply with
#   kubectl apply -f deploy/k8s/
# The image is the repo's Dockerfile built with TORCH_VARIANT=cu128 and pushed to your registry.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: silica
  labels: {app.kubernetes.io/name: silica}
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: silica}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}   # a new replica is Ready before an old one drains
  template:
    metadata:
      labels: {app.kubernetes.io/name: silica}
      annotations:
        # scraped by Prometheus (annotation-based discovery; with the Prometheus Operator use the
        # PodMonitor in hpa.yaml instead)
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # > SILICA_DRAIN_TIMEOUT_S + preStop sleep: SIGTERM drains; SIGKILL only after this
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: silica
          image: registry.example.com/silica:cu128   # docker build --build-arg TORCH_VARIANT=cu128 .
          args: ["serve"]
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: SILICA_HOST, value: "0.0.0.0"}
            - {name: SILICA_PORT, value: "8000"}
            - {name: SILICA_MODEL, value: /models/silica}      # checkpoint directory in the volume
            - {name: SILICA_DEVICE, value: cuda}
            - {name: SILICA_MAX_BATCH_SIZE, value: "8"}
            - {name: SILICA_MAX_QUEUE, value: "64"}
            - {name: SILICA_DRAIN_TIMEOUT_S, value: "30"}
            # the ingress / service proxy in front: trust its X-Forwarded-For (client address for HTTP fairness)
            - {name: SILICA_FORWARDED_ALLOW_IPS, value: "*"}
            - {name: HF_HUB_OFFLINE, value: "1"}
            - name: SILICA_API_KEYS
              valueFrom: {secretKeyRef: {name: silica-api-keys, key: keys, optional: true}}
          resources:
            requests: {cpu: "4", memory: 12Gi, nvidia.com/gpu: 1}
            limits: {cpu: "8", memory: 16Gi, nvidia.com/gpu: 1}
          # model load + warm-up can take minutes on a cold node: the startup probe covers it,
          # readiness then follows /readyz (503 while warming or draining), liveness /healthz
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 60     # 5 min
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1      # leave the Service endpoints at the first 503 (draining)
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              # let kube-proxy / ingress controllers drop this endpoint before SIGTERM arrives
              # (the `sleep` action needs Kubernetes >= 1.30; on older clusters use
              # exec: {command: ["python", "-c", "import time; time.sleep(5)"]})
              sleep: {seconds: 5}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: cache, mountPath: /home/silica/.cache}
            - {name: tmp, mountPath: /tmp}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
      volumes:
        - name: models
          persistentVolumeClaim: {claimName: silica-models, readOnly: true}
        - name: cache
          emptyDir: {}
        - name: tmp
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: silica
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: silica}
