# In-cluster clients that want one stable address. gRPC runs over long-lived HTTP/2
# connections, so kube-proxy balances per connection, not per plan: clients that need
# per-plan balancing use cvp-server-headless.
apiVersion: v1
kind: Service
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
    app.kubernetes.io/component: api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: cvp-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9400
      targetPort: metrics
      protocol: TCP
      appProtocol: http
