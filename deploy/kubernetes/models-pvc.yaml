# The policies, one *.onnx per building: written by the training Job, read by every service replica.
# ReadWriteMany so that pods on any node mount it (NFS, CephFS, EFS, Filestore, Azure Files, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dpc-models
  labels:
    app.kubernetes.io/name: dpc-service
    app.kubernetes.io/part-of: dpc-buildings
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
---
# The buildings' logs (docs/contracts.md, section 1), read by the training Job.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dpc-data
  labels:
    app.kubernetes.io/name: dpc-trainer
    app.kubernetes.io/part-of: dpc-buildings
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 10Gi
