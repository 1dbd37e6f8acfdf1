# Replicas follow CPU: inference is CPU-bound and the service keeps no state, so more pods = more buildings.
# Utilization is relative to the pod's CPU request (500m in deployment.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dpc-service
  labels:
    app.kubernetes.io/name: dpc-service
    app.kubernetes.io/part-of: dpc-buildings
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dpc-service
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
---
# Voluntary disruptions (node drains, upgrades) never take the last replica away.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: dpc-service
  labels:
    app.kubernetes.io/name: dpc-service
    app.kubernetes.io/part-of: dpc-buildings
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dpc-service
