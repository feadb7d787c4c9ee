# ReadOnlyMany so every replica mounts the same bundle; needs a storage class that offers it
# (NFS, CephFS, a cloud file store). Fill it once, e.g. from a Job or `kubectl cp` to a pod
# that mounts it read-write.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: cvp-bundles
  labels:
    app.kubernetes.io/name: cvp-server
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 20Gi
