# One stable address in front of every ready replica. kube-proxy spreads connections over the
# pods whose readinessProbe (/readyz) passes, so a pod that is still loading or warming its
# models gets no traffic. Expose it outside the cluster with an Ingress / Gateway, or set
# `type: LoadBalancer` here.
# The selector names the app, not the variant: CPU and GPU pods (deployment-gpu.yaml) may serve
# behind the same Service. Spreading is per connection, not per load, so prefer one variant per
# Service when both run (copy this file with `equigspr.io/variant: gpu` added to the selector).
apiVersion: v1
kind: Service
metadata:
  name: equigspr
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: equigspr
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
