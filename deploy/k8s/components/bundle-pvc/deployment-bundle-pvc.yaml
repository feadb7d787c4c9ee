apiVersion: apps/v1
kind: Deployment
metadata:
  name: cvp-server
spec:
  template:
    spec:
      containers:
        - name: cvp-server
          env:
            - name: CVP_BUNDLE
              value: /bundles/current
          volumeMounts:
            - name: bundles
              mountPath: /bundles
              readOnly: true
      volumes:
        - name: bundles
          persistentVolumeClaim:
            claimName: cvp-bundles
            readOnly: true
