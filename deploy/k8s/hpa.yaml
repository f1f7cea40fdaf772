# More load = more replicas. Each pod runs one server process sized by its CPU request, so CPU
# utilisation (of the request) is a faithful load signal: at 70 % the HPA adds pods, and the
# Service spreads new connections over them. Scale-up is quick (doubling every 30 s at most),
# scale-down waits 5 minutes so that bursty batch jobs do not make the fleet flap.
# The Deployment leaves `replicas` unset so that re-applying it never fights the HPA.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: equigspr
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: equigspr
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
    scaleUp:
      stabilizationWindowSeconds: 0
      selectPolicy: Max
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
        - type: Pods
          value: 4
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      selectPolicy: Max
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
