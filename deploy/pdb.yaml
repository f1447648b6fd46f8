apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: dsse
  labels:
    app.kubernetes.io/name: dsse
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dsse
