# The CPU fleet. One pod = one container = one `equigspr serve` process (one uvicorn worker,
# micro-batching concurrent requests into one onnxruntime run). More load = more pods (hpa.yaml),
# never more processes per pod. Image: `docker build -t equigspr:0.1.0 .` (see docs/deploy.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: equigspr
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
    equigspr.io/variant: cpu
spec:
  # replicas: left to the HorizontalPodAutoscaler (hpa.yaml: 2 to 20)
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: equigspr
      equigspr.io/variant: cpu
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: equigspr
        app.kubernetes.io/part-of: equigspr
        equigspr.io/variant: cpu
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # spread replicas over nodes: one machine going away takes a share, not the service
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: equigspr
              equigspr.io/variant: cpu
      containers:
        - name: equigspr
          image: equigspr:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: equigspr-config
          env:
            - name: EQUIGSPR_PORT
              value: "8000"
            # thread pools = the CPU request (rounded up): onnxruntime's own default counts the
            # node's cores, and several pods per node would then oversubscribe it
            - name: EQUIGSPR_INTRA_OP_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: equigspr
                  resource: requests.cpu
                  divisor: "1"
            - name: EQUIGSPR_CPU_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: equigspr
                  resource: requests.cpu
                  divisor: "1"
            # the memory budget (bytes requests in flight may hold, docs/deploy.md) is derived
            # from the container's own limit: past it requests get 503 before their bodies are
            # read, so the pod stays under its limit instead of being OOM-killed
            - name: EQUIGSPR_MEMORY_LIMIT_BYTES
              valueFrom:
                resourceFieldRef:
                  containerName: equigspr
                  resource: limits.memory
                  divisor: "1"
            # optional: create the Secret to require `Authorization: Bearer <key>`
            #   kubectl create secret generic equigspr-api-key --from-literal=api-key=...
            - name: EQUIGSPR_API_KEY
              valueFrom:
                secretKeyRef:
                  name: equigspr-api-key
                  key: api-key
                  optional: true
          # requests = limits for CPU: a pod always has the cores its thread pools are sized for
          # (Guaranteed QoS, no CFS throttling surprises). Memory: the server itself (models,
          # onnxruntime arenas) takes about 300 MB; the rest of the limit, less reserves, is the
          # memory budget of the requests in flight (EQUIGSPR_MEMORY_LIMIT_BYTES above;
          # measured peaks in docs/deploy.md).
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # process up (liveness must not kill a pod that is still loading): up to 2 minutes
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # models loaded and warmed: only then does the Service send traffic
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # the event loop answers: restart a wedged process
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # let the endpoints controller take the pod out of the Service before SIGTERM; uvicorn
          # then finishes the requests in flight within terminationGracePeriodSeconds
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        # the only writable path: spooled multipart uploads and temporary files
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
