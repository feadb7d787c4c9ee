# cvp-server fleet: the parts every overlay shares. Render an overlay, not this:
#   kubectl kustomize deploy/k8s/overlays/gpu     (L40S-class GPU nodes, monitoring, HPA)
#   kubectl kustomize deploy/k8s/overlays/cpu     (demo bundle on CPU, e.g. a kind cluster)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: cvp
labels:
  - pairs:
      app.kubernetes.io/part-of: cvp
      app.kubernetes.io/managed-by: kustomize
resources:
  - namespace.yaml
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - service-headless.yaml
  - pdb.yaml
# The server's TOML (keys: docs/operations.md). A content hash is appended to the name, so an
# edit rolls the Deployment.
configMapGenerator:
  - name: cvp-server-config
    files:
      - server.toml
images:
  - name: cvp-server
    newName: cvp-server
    newTag: latest
