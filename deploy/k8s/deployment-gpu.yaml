# The GPU fleet: the CUDA image (`docker build --build-arg VARIANT=cuda -t equigspr:0.1.0-cuda .`),
# one GPU per pod, strict CUDA mode (the process refuses to start if a session would fall back
# to CPU, so a node without a working driver shows up as a crash, not as a slow pod).
# Needs the NVIDIA device plugin (nvidia.com/gpu resource) and a driver >= 580 (CUDA 13).
# Apply: kubectl apply -f deploy/k8s/configmap.yaml -f deploy/k8s/deployment-gpu.yaml
apiVersion: apps/v1
kind: Deployment
metadata:
  name: equigspr-gpu
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
    equigspr.io/variant: gpu
spec:
  # replicas: left to the HorizontalPodAutoscaler below (1 to 4)
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: equigspr
      equigspr.io/variant: gpu
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # GPUs are scarce: replace one pod at a time rather than asking for a surge GPU
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: equigspr
        app.kubernetes.io/part-of: equigspr
        equigspr.io/variant: gpu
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
      # GPU nodes are usually tainted so that only GPU work lands there
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # nodeSelector:
      #   nvidia.com/gpu.present: "true"      # (GPU feature discovery label, if installed)
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: equigspr
              equigspr.io/variant: gpu
      containers:
        - name: equigspr
          image: equigspr:0.1.0-cuda
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: equigspr-config
          env:
            # these win over the ConfigMap's CPU values
            - name: EQUIGSPR_PROVIDERS
              value: "cuda,cpu"
            - name: EQUIGSPR_REQUIRE_CUDA
              value: "true"
            # a GPU run costs about the same for 1 or 32 pairs: batch more, wait less
            - name: EQUIGSPR_BATCH_MAX_SIZE
              value: "32"
            - name: EQUIGSPR_BATCH_MAX_WAIT_MS
              value: "2"
            - name: EQUIGSPR_MAX_IN_FLIGHT
              value: "128"
            - name: EQUIGSPR_PORT
              value: "8000"
            # decode, preprocessing, the solver and ICP stay on the CPU: size them to the request
            - name: EQUIGSPR_CPU_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: equigspr
                  resource: requests.cpu
                  divisor: "1"
            - name: EQUIGSPR_INTRA_OP_THREADS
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
            # the CUDA driver's JIT cache must be writable with a read-only root filesystem
            - name: CUDA_CACHE_PATH
              value: /tmp/cuda-cache
            - name: EQUIGSPR_API_KEY
              valueFrom:
                secretKeyRef:
                  name: equigspr-api-key
                  key: api-key
                  optional: true
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
          # CUDA and cuDNN initialisation plus warm-up: up to 3 minutes
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 90
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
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
        - name: tmp
          emptyDir:
            sizeLimit: 4Gi
---
# GPU pods still do decode, preprocessing, the solver and ICP on their CPUs, so CPU utilisation
# of the request is a usable scaling signal; for a sharper one, scale on the in-flight gauge of
# /metrics through a Prometheus adapter (deploy/README.md).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: equigspr-gpu
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
    equigspr.io/variant: gpu
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: equigspr-gpu
  minReplicas: 1
  maxReplicas: 4
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: equigspr-gpu
  labels:
    app.kubernetes.io/name: equigspr
    app.kubernetes.io/part-of: equigspr
    equigspr.io/variant: gpu
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: equigspr
      equigspr.io/variant: gpu
