# The service's settings (service/settings.py), one DSSE_* variable per key.
# DSSE_API_TOKEN is a secret: create it with
#   kubectl create secret generic dsse-token --from-literal=DSSE_API_TOKEN=...
apiVersion: v1
kind: ConfigMap
metadata:
  name: dsse-settings
  labels:
    app.kubernetes.io/name: dsse
data:
  DSSE_MODELS_DIR: /app/models
  DSSE_LOG_LEVEL: info
  DSSE_MAX_BODY_BYTES: "33554432"
  DSSE_MAX_MEASUREMENTS: "10000"
  DSSE_MAX_BATCH: "1000"
  DSSE_ONNX_THREADS: "1"
  DSSE_ONNX_BATCH_THREADS: "1"
  DSSE_ESTIMATE_THREADS: "1"
  # WLS and auto in a worker process of their own: the probes and P2N2 keep the event
  # loop's GIL, and auto keeps its rate when they flood the pod (the pod's memory holds
  # the feeders and models twice).
  DSSE_ESTIMATE_PROCESSES: "1"
  # The estimates go to that process: the event loop runs none of them itself (true only
  # where a worker has one core and no estimation process).
  DSSE_ESTIMATE_INLINE: "false"
  # Estimates waiting beyond the one running: at ~6 ms each, 64 is under half a second
  # of queue; a fuller pod answers 503 with Retry-After and the Service sends the
  # client's retry to a pod with room.
  DSSE_MAX_QUEUE: "64"
  # FastAPI's OpenTelemetry to the global providers (the metrics are Prometheus's at /metrics)
  DSSE_OPENTELEMETRY: "false"
