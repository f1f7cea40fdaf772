# kubectl apply -k deploy/k8s   -> the CPU fleet: settings, Deployment, Service, HPA, PDB.
# The GPU fleet is deployment-gpu.yaml (its own Deployment, HPA and PDB); add it to
# `resources` below, or apply it on its own: kubectl apply -f deploy/k8s/deployment-gpu.yaml
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# Point the image at your registry (this rewrites every image named `equigspr`, so keep the
# GPU Deployment out of this kustomization or give it its own `images` entry):
# images:
#   - name: equigspr
#     newName: registry.example.com/equigspr
#     newTag: 0.1.0
