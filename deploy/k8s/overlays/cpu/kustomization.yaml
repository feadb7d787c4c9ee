# The demo bundle on CPU, for a local cluster (kind, k3d, minikube): no GPU, no Prometheus
# Operator objects, fixed replica count.
#   docker build -t cvp-server:dev . && kind load docker-image cvp-server:dev
#   kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: deployment-cpu.yaml
configMapGenerator:
  - name: cvp-server-config
    behavior: replace
    files:
      - server.toml
images:
  - name: cvp-server
    newName: cvp-server
    newTag: dev
