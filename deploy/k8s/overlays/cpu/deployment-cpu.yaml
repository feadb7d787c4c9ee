apiVersion: apps/v1
kind: Deployment
metadata:
  name: cvp-server
spec:
  replicas: 2
  template:
    spec:
      containers:
        - name: cvp-server
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
