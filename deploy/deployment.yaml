# One pod = one `dsse serve` worker on one core (the bench: a worker uses one core; more
# cores in a pod would need --workers, more pods are simpler to schedule and scale).
# The models are an image layer: the Dockerfile copies models/ to /app/models. To serve
# models from a volume instead, mount it at /app/models (see the commented volume).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dsse
  labels:
    app.kubernetes.io/name: dsse
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: dsse
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dsse
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: dsse
          image: dsse:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dsse", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "1"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: dsse-settings
          env:
            - name: DSSE_API_TOKEN
              valueFrom:
                secretKeyRef:
                  name: dsse-token
                  key: DSSE_API_TOKEN
                  optional: true
          resources:
            # from `dsse bench --only load`: one worker serves auto on its event loop and
            # its pool thread, 1.6-1.7 cores where it has two, and one core at its
            # request's rate; after auto, p2n2 and wls load the worker's RSS is ~346 MiB
            # serving IEEE 123 (plus ~5 MiB per extra feeder, bench group many_feeders)
            requests:
              cpu: "1"
              memory: 400Mi
            limits:
              memory: 1Gi
          startupProbe:
            # loading the feeders (ONNX sessions, WLS structure) takes seconds per feeder
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 90
          readinessProbe:
            # 503 until a feeder can be estimated
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            # answered on the event loop even while the estimation pool is saturated
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            # - name: models
            #   mountPath: /app/models
            #   readOnly: true
      volumes:
        - name: tmp
          emptyDir: {}
        # - name: models
        #   persistentVolumeClaim:
        #     claimName: dsse-models
