# hydra-server on one GPU per replica. Needs Kubernetes >= 1.27 (native gRPC probes) and the
# NVIDIA device plugin (nvidia.com/gpu).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hydra-server
  labels:
    app.kubernetes.io/name: hydra-server
    app.kubernetes.io/component: planner
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: hydra-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never drop below the current capacity; a surge replica needs a spare GPU, else the
      # rollout waits for one.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: hydra-server
        app.kubernetes.io/component: planner
      annotations:
        # For Prometheus setups that use annotation-based discovery; prometheus-operator uses
        # podmonitor.yaml instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # preStop sleep (5 s) + --grace (20 s) to drain + 15 s for the worker's last plan and exit.
      # Health-checking clients (client-config.yaml) leave at the drain's start (SIGTERM, after the
      # sleep): the server reports NOT_SERVING first, then refuses new calls with UNAVAILABLE,
      # which they retry on another pod; Drive sessions end after their current plan and reconnect
      # elsewhere (benchmarks/results/failover.md).
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: hydra-server
          image: hydra-server:latest
          imagePullPolicy: IfNotPresent
          # Appended to the image's ENTRYPOINT (hydra-server --host 0.0.0.0 --metrics-host
          # 0.0.0.0 --checkpoint demo); a repeated flag overrides the image's.
          args:
            - --grace
            - "20"
            - --latency-budget-ms
            - "1000"
            - --max-queue
            - "8"
            - --device
            - cuda
          env:
            # The image's user has no home; caches (torch, Python) go to the writable /tmp.
            - name: HOME
              value: /tmp
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9100
              protocol: TCP
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
          # Model load + warm-up plan before health says SERVING: up to 5 minutes. The probes ask
          # for the service name the clients' health checks watch (client-config.yaml).
          startupProbe:
            grpc:
              port: 50051
              service: hydra.v1.HydraPlanner
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          # NOT_SERVING while draining takes the pod out of the Service's endpoints at once.
          readinessProbe:
            grpc:
              port: 50051
              service: hydra.v1.HydraPlanner
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # Restart only a server that stops answering: 3 x 10 s outlasts the whole drain
          # (NOT_SERVING for up to --grace), so a draining pod is not restarted.
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Keep serving while endpoint removal propagates to DNS and kube-proxy, so a client
            # that resolves the name now does not get this pod; SIGTERM (and the drain) follows.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # Writable scratch for torch and Python caches under a read-only root.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
