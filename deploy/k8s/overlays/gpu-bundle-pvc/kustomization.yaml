# The GPU fleet serving the bundle from the cvp-bundles PVC instead of the baked demo bundle.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../gpu
components:
  - ../../components/bundle-pvc
