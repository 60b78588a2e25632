# values.yaml fragment for the prometheus-community/prometheus-adapter Helm chart (or the `rules:`
# section of its ConfigMap when installed from manifests). Exposes the gauge `silica_queue_depth`
# (frames waiting for the model, exported by every replica at /metrics) per pod, averaged over
# 1 minute so the HPA does not chase single bursts.
rules:
  default: false
  custom:
    - seriesQuery: 'silica_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^silica_queue_depth$"
        as: "silica_queue_depth"
      metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
