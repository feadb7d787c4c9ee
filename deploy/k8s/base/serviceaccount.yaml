apiVersion: v1
kind: ServiceAccount
metadata:
  name: cvp-server
  labels:
    app.kubernetes.io/name: cvp-server
automountServiceAccountToken: false
