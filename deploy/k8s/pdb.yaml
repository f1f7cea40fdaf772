# Keep at least one replica serving while nodes are drained (upgrades, autoscaler scale-in).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: equigspr
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: equigspr
      equigspr.io/variant: cpu
