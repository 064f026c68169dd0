# Every training pod writes its run folder here and the server serves what is here. Twelve pods
# on different nodes and the server share it, so it must be ReadWriteMany (NFS, CephFS, EFS, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: shapepose-runs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
