# Serve a bundle from a PersistentVolumeClaim instead of the one baked into the image.
# Put the bundle directory (bundle.toml + TorchScript files, docs/bundle-format.md) at
# current/ on the volume; CVP_BUNDLE overrides the `bundle` key of server.toml.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - pvc.yaml
patches:
  - path: deployment-bundle-pvc.yaml
