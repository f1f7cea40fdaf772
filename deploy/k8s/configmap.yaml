# Settings of the service (service/settings.py; every variable is listed in docs/settings.md).
# The Deployments read this with envFrom; an `env:` entry in a Deployment wins over it (the
# GPU Deployment overrides the provider settings that way). Thread counts are not here: each
# Deployment sets them from its own CPU request (Downward API), so they follow the request.
apiVersion: v1
kind: ConfigMap
metadata:
  name: equigspr-config
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
data:
  EQUIGSPR_PROVIDERS: "cpu"
  EQUIGSPR_REQUIRE_CUDA: "false"
  EQUIGSPR_LOG_FORMAT: "json"
  EQUIGSPR_LOG_LEVEL: "INFO"
  EQUIGSPR_WARMUP: "true"
  # micro-batching inside one pod: pairs that arrive within the wait share one onnxruntime run
  EQUIGSPR_BATCH_MAX_SIZE: "8"
  EQUIGSPR_BATCH_MAX_WAIT_MS: "5"
  # back-pressure: past this many requests in flight a pod answers 503 + Retry-After, and the
  # client (or the load balancer's retry) goes to another replica
  EQUIGSPR_MAX_IN_FLIGHT: "32"
  EQUIGSPR_RETRY_AFTER_S: "1"
  EQUIGSPR_MAX_BODY_BYTES: "67108864"
  # hostile or broken clients (docs/deploy.md, "Limits per request"): slow headers and bodies
  # are cut, a registration has a deadline
  EQUIGSPR_HEADER_TIMEOUT_S: "10"
  EQUIGSPR_BODY_TIMEOUT_S: "60"
  EQUIGSPR_BODY_MIN_RATE_BYTES_S: "65536"
  EQUIGSPR_REQUEST_TIMEOUT_S: "60"
  EQUIGSPR_MAX_CONNECTIONS: "1024"
  EQUIGSPR_MAX_BATCH_PAIRS: "16"
  EQUIGSPR_DEFAULT_PROFILE: "indoor"
  EQUIGSPR_REFINE_DEFAULT: "true"
