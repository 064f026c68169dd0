# Only HTTP to the server's port reaches its pods (from any pod or the ingress, which the Service
# fronts); the server opens no connection of its own, so it may send nothing but DNS. The
# training pods take scrapes on their metrics port and send nothing either (the runs volume is
# mounted by the kubelet, not reached over the pod network).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: shapepose-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: shapepose-server
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - ports:
        - protocol: TCP
          port: 8080
  egress:
    - ports:
        - protocol: UDP
          port: 53
        - protocol: TCP
          port: 53
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: shapepose-train
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: shapepose-train
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - ports:
        - protocol: TCP
          port: 9100
  egress:
    - ports:
        - protocol: UDP
          port: 53
        - protocol: TCP
          port: 53
