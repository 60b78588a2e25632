# Scale on queue depth, the saturation signal of a batch-scheduled GPU service (CPU/GPU utilisation
# is ~100% at any load above one batch, so it cannot tell "busy" from "overloaded").
#
# Needs: Prometheus scraping the pods' /metrics, and prometheus-adapter exposing the per-pod metric
# `silica_queue_depth` through the custom metrics API (custom.metrics.k8s.io). The adapter rule is
# in prometheus-adapter-rules.yaml (values for the prometheus-community/prometheus-adapter chart).
# Check:  kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/default/pods/*/silica_queue_depth"
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: silica
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: silica}
  minReplicas: 2
  maxReplicas: 16
  metrics:
    - type: Pods
      pods:
        metric: {name: silica_queue_depth}
        # about one batch (SILICA_MAX_BATCH_SIZE) waiting per replica on average; a replica rejects
        # with 503 only at SILICA_MAX_QUEUE (64), so there is room while new pods warm up
        target: {type: AverageValue, averageValue: "8"}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - {type: Pods, value: 4, periodSeconds: 60}
    scaleDown:
      # GPU pods are slow to start: scale down slowly
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 120}
---
# With the Prometheus Operator: scrape every replica's /metrics.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: silica
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: silica}
  podMetricsEndpoints:
    - {port: http, path: /metrics, interval: 10s}
