# shapepose on a cluster: `kubectl apply -k deploy/k8s` (render with `kubectl kustomize deploy/k8s`).
# - runs-volume.yaml: the shared volume the trainers write and the server reads;
# - train-job.yaml: an Indexed Job, one pod per (category, model) pair, twelve in parallel;
# - server.yaml: the HTTP server over the same volume, with probes and a Service;
# - network-policy.yaml: only the HTTP and metrics ports in, only DNS out;
# - autoscaling.yaml: 2 to 8 server replicas on CPU, and a disruption budget of one.
# Every pod runs as a non-root user on a read-only root filesystem, with no capabilities.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: shapepose
resources:
  - namespace.yaml
  - runs-volume.yaml
  - train-job.yaml
  - server.yaml
  - network-policy.yaml
  - autoscaling.yaml
images:
  # A pinned tag: the crate's version (tests/deploy.rs holds it to Cargo.toml). Build it with
  # `docker build -t shapepose:0.1.0 .`, or point newName at your registry.
  - name: shapepose
    newName: shapepose
    newTag: "0.1.0"
