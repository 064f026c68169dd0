# shapepose on a cluster: `kubectl apply -k deploy/k8s` (render with `kubectl kustomize deploy/k8s`).
# - runs-volume.yaml: the shared volume the trainers write and the server reads;
# - train-job.yaml: an Indexed Job, one pod per (category, model) pair, twelve in parallel;
# - server.yaml: the HTTP server over the same volume, with probes and a Service.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: shapepose
resources:
  - namespace.yaml
  - runs-volume.yaml
  - train-job.yaml
  - server.yaml
images:
  - name: shapepose
    newName: shapepose
    newTag: latest
