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
  # WLS on the pool's thread, no estimation process: WLS gives up the GIL for the whole
  # estimate and auto's P2N2 part runs on the event loop, so a thread serves more than a
  # process (README, "Under load") and the pod holds the feeders and models once. "1"
  # keeps long estimates of the general path (bad data, the sparse formulation of very
  # large feeders) and a pod's heavy P2N2 traffic off the event loop's lock, for twice
  # the memory.
  DSSE_ESTIMATE_PROCESSES: "0"
  # The estimates go to that thread: the event loop runs none of them itself (true only
  # where a worker has one core and no more: --workers as many as the pod's cores).
  DSSE_ESTIMATE_INLINE: "false"
  # Estimates waiting beyond the one running: at ~6 ms each, 64 is under half a second
  # of queue; a fuller pod answers 503 with Retry-After and the Service sends the
  # client's retry to a pod with room.
  DSSE_MAX_QUEUE: "64"
  # FastAPI's OpenTelemetry to the global providers (the metrics are Prometheus's at /metrics)
  DSSE_OPENTELEMETRY: "false"
