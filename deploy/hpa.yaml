# Scale on CPU: an estimate is CPU work, and a pod at its one core is at its rate.
# 1,000 feeders posting every 2 s with method auto need 5 pods at ~170 auto/s a pod
# (README, "Scaling out"); maxReplicas leaves room for a slower node or a burst.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dsse
  labels:
    app.kubernetes.io/name: dsse
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dsse
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
