# A training pod with the puzzles-warp service as a native sidecar (Kubernetes >= 1.29: an init
# container with restartPolicy Always starts before the trainer, is probed, and stops after it).
# Both containers share the pod's network namespace, so the trainer reaches the service on
# 127.0.0.1 and the service never listens on the pod IP. Probes are exec probes for that reason
# (an httpGet probe would come from the kubelet to the pod IP).
#
# The token is optional; with it, create the secret first:
#   kubectl create secret generic puzzles-warp-token --from-literal=token=$(openssl rand -hex 16)
apiVersion: v1
kind: Pod
metadata:
  name: trainer-with-puzzles-warp
  labels:
    app: trainer
spec:
  restartPolicy: Never
  # Longer than the service's drain timeout (PUZZLES_WARP_DRAIN_TIMEOUT_S), so SIGTERM can drain.
  terminationGracePeriodSeconds: 45
  volumes:
    - name: scenes
      emptyDir: {}
    # The pipeline workers' exchange directory (contact sheets, bodies the arenas have no room
    # for) is made on /dev/shm; a container's default one is 64 MiB. Memory-backed volumes count
    # against the container's memory limit.
    - name: shm
      emptyDir:
        medium: Memory
        sizeLimit: 1Gi
  initContainers:
    - name: puzzles-warp
      image: ghcr.io/example/puzzles-warp:0.1.0
      restartPolicy: Always
      env:
        - name: PUZZLES_WARP_HOST
          value: "127.0.0.1"
        - name: PUZZLES_WARP_PORT
          value: "8000"
        - name: PUZZLES_WARP_DEVICE
          value: "cuda:0"
        - name: PUZZLES_WARP_STORE
          value: /scenes
        # Device bytes of resident scenes, per pipeline worker: every worker may hold every hot
        # scene, so 5 x 2 GiB of the GPU's memory at most.
        - name: PUZZLES_WARP_CACHE_BYTES
          value: "2147483648"
        # The layout measured fastest on one H100 and a 16-core host (benchmarks/RESULTS.md): six
        # HTTP processes in front of five pipeline worker processes sharing the GPU.
        - name: PUZZLES_WARP_HTTP_WORKERS
          value: "6"
        - name: PUZZLES_WARP_PIPELINE_WORKERS
          value: "5"
        - name: PUZZLES_WARP_DRAIN_TIMEOUT_S
          value: "30"
        - name: PUZZLES_WARP_TOKEN
          valueFrom:
            secretKeyRef:
              name: puzzles-warp-token
              key: token
      resources:
        limits:
          # A GPU of its own: the device plugin gives each container exclusive GPUs.
          nvidia.com/gpu: 1
          # Each pipeline worker maps a body arena (--body-arena-mb, 256 MiB) and keeps up to
          # --pinned-idle-bytes (512 MiB) of page-locked staging; /dev/shm above counts too.
          memory: 24Gi
        requests:
          # Measured under full load: 8-11 of 16 cores busy, of which ~2 were the load generator's
          # (the trainer's side here).
          cpu: "8"
          memory: 16Gi
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        allowPrivilegeEscalation: false
        capabilities:
          drop: ["ALL"]
      volumeMounts:
        - name: scenes
          mountPath: /scenes
        - name: shm
          mountPath: /dev/shm
      # The trainer starts only once this succeeds: kernels compiled, warm-up clip made.
      startupProbe:
        exec:
          command: ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('PUZZLES_WARP_PORT', '8000'), timeout=4)"]
        periodSeconds: 2
        failureThreshold: 150
      readinessProbe:
        exec:
          command: ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('PUZZLES_WARP_PORT', '8000'), timeout=4)"]
        periodSeconds: 10
      livenessProbe:
        exec:
          command: ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('PUZZLES_WARP_PORT', '8000'), timeout=4)"]
        periodSeconds: 20
        failureThreshold: 3
  containers:
    - name: trainer
      image: ghcr.io/example/trainer:latest
      command: ["python", "train.py"]
      env:
        # train.py: ClipDataset(os.environ["PUZZLES_WARP_URL"], scenes, params, token=os.environ.get("PUZZLES_WARP_TOKEN"))
        - name: PUZZLES_WARP_URL
          value: http://127.0.0.1:8000
        - name: PUZZLES_WARP_TOKEN
          valueFrom:
            secretKeyRef:
              name: puzzles-warp-token
              key: token
      resources:
        limits:
          nvidia.com/gpu: 7
