# Scale on queued work per replica, not CPU: the model runs on the GPU, so CPU stays low while
# plans queue. Pods metrics come from the custom metrics API, which needs prometheus-adapter (or
# another adapter) exposing hydra_queue_depth per pod; see deploy/README.md.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: hydra-server
  labels:
    app.kubernetes.io/name: hydra-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: hydra-server
  minReplicas: 1
  maxReplicas: 4
  metrics:
    - type: Pods
      pods:
        metric:
          name: hydra_queue_depth
        target:
          # Average jobs waiting per replica (of --max-queue 8).
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
    # Removing a replica ends its Drive streams (the robots reconnect elsewhere): scale down
    # slowly and one pod at a time.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
