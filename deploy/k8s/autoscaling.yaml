# The server scales out across nodes on CPU (each plan and encode is CPU-bound on the CPU
# backend), from the two replicas of server.yaml up to eight, and a voluntary disruption (a node
# drain, an upgrade) always leaves one replica serving.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: shapepose-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: shapepose-server
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # A model loads in seconds, but a burst of plans is short: wait before scaling in.
    scaleDown:
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: shapepose-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: shapepose-server
