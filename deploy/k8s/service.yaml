# ClusterIP Service over the ready replicas (kube-proxy balances connections; for per-request
# balancing of long-lived HTTP/1.1 keep-alive connections and WebSockets put an ingress in front).
apiVersion: v1
kind: Service
metadata:
  name: silica
  labels: {app.kubernetes.io/name: silica}
spec:
  selector: {app.kubernetes.io/name: silica}
  ports:
    - {name: http, port: 80, targetPort: http}
---
# ingress-nginx: the same limits as deploy/nginx/nginx.conf.template (body size = the service's
# SILICA_MAX_UPLOAD_BYTES, long read timeout for WebSocket streams; upgrade is automatic).
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: silica
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: 32m
    nginx.ingress.kubernetes.io/proxy-connect-timeout: "2"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout http_503"
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
spec:
  ingressClassName: nginx
  rules:
    - host: silica.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service: {name: silica, port: {name: http}}
