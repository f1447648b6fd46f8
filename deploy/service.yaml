apiVersion: v1
kind: Service
metadata:
  name: dsse
  labels:
    app.kubernetes.io/name: dsse
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dsse
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
