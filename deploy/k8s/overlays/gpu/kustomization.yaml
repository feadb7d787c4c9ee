# Production fleet: one GPU per replica on L40S-class nodes, ServiceMonitor, PrometheusRule, HPA.
#   kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/monitoring
patches:
  - path: deployment-gpu.yaml
configMapGenerator:
  - name: cvp-server-config
    behavior: replace
    files:
      - server.toml
images:
  - name: cvp-server
    newName: registry.example.com/cvp/cvp-server   # set to your registry
    newTag: "0.1.0"
