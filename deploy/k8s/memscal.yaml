# memscal instances (docs/deploy.md, "A cluster: shared PostgreSQL and object store").
# A StatefulSet and not a Deployment: an instance id is part of every key and clients trust
# each id (memscal trust add memscal-N KEY), so the ids must be stable and known in
# advance; StatefulSet pods are memscal-0, memscal-1, ... (the pod name is the instance
# id), and a replaced pod keeps its name. Nothing else is stateful: /data is a scratch
# emptyDir; jobs, units and uploads are in PostgreSQL, logs and results in the object
# store (memscal-external), so any pod can pick up any job or upload.
#
# Secrets (created with kubectl, never in files; docs/deploy.md):
#   memscal-db           password                              PostgreSQL password (PGPASSWORD)
#   memscal-s3           access-key-id, secret-access-key      object store credentials
#   memscal-service-tls  ca.pem, service.pem, service-key.pem  deploy/make-certs.sh output
#   memscal-identity     identity.pem                          Ed25519 key shared by all pods
apiVersion: v1
kind: Service
metadata:
  name: memscal
  labels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
spec:
  # headless: stable DNS names for the pods (memscal-0.memscal) and a scrape target; the
  # clients never use it (they reach the instances through the router over Zenoh)
  clusterIP: None
  selector: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
  ports:
    - name: metrics
      port: 9464
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: memscal
  labels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
spec:
  serviceName: memscal
  # no "replicas": the scaler (scaling-keda.yaml, or scaling-hpa.yaml) sets them from the
  # queue, and a kubectl apply would reset them (1 until a scaler runs). Clients must
  # trust memscal-0 .. memscal-(maxReplicaCount - 1).
  # the pods do not depend on each other: start and stop them in parallel
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
  template:
    metadata:
      labels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
      annotations:
        # for a Prometheus that discovers pods by annotation (else a PodMonitor on port
        # "metrics"); scaling-hpa.yaml needs memscal_queue_depth in Prometheus
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM stops the workers and queues their jobs again (released for another pod at
      # once); a few seconds suffice, 60 leaves room for a slow store
      terminationGracePeriodSeconds: 60
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        # the Secret volumes below are group-readable (0440) by this group
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
      containers:
        - name: memscal
          # deploy/Containerfile, pushed to your registry
          image: registry.example.com/memscal:0.1.0
          command: ["memscal", "serve"]
          args:
            - --data
            - /data
            - --instance
            - $(POD_NAME)
            - --config
            - /etc/memscal/config/service-cluster.json
            - --store
            - $(MEMSCAL_STORE)
            - --blobs
            - $(MEMSCAL_BLOBS)
          env:
            # the smoother's temporary files (~190 MB per hour of log) on the data volume
            - name: TMPDIR
              value: /data
            - name: POD_NAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
            - name: MEMSCAL_STORE
              valueFrom:
                configMapKeyRef: {name: memscal-external, key: MEMSCAL_STORE}
            - name: MEMSCAL_BLOBS
              valueFrom:
                configMapKeyRef: {name: memscal-external, key: MEMSCAL_BLOBS}
            - name: MEMSCAL_S3_ENDPOINT
              valueFrom:
                configMapKeyRef: {name: memscal-external, key: MEMSCAL_S3_ENDPOINT}
            - name: AWS_DEFAULT_REGION
              valueFrom:
                configMapKeyRef: {name: memscal-external, key: AWS_DEFAULT_REGION}
            - name: PGSSLMODE
              valueFrom:
                configMapKeyRef: {name: memscal-external, key: PGSSLMODE}
            - name: PGPASSWORD
              valueFrom:
                secretKeyRef: {name: memscal-db, key: password}
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef: {name: memscal-s3, key: access-key-id}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef: {name: memscal-s3, key: secret-access-key}
            - name: PYTHONUNBUFFERED
              value: "1"
          ports:
            - name: metrics
              containerPort: 9464
          # /live: the process serves; /ready: the store answers a query and the Zenoh
          # session is open (metrics_listen in service-cluster.json)
          startupProbe:
            httpGet: {path: /live, port: metrics}
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet: {path: /live, port: metrics}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          readinessProbe:
            httpGet: {path: /ready, port: metrics}
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 3
          # one worker solves on about one core; a 1-h log peaks at about 1.1 GB (4 h:
          # 3.2 GB: raise the limit to 4Gi where 4-h logs are submitted). No CPU limit: a
          # throttled solver only takes longer.
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: scratch, mountPath: /data}
            - {name: config, mountPath: /etc/memscal/config, readOnly: true}
            - {name: service-tls, mountPath: /etc/memscal/tls, readOnly: true}
            - {name: identity, mountPath: /etc/memscal/identity, readOnly: true}
      volumes:
        # scratch only: worker logs and a cache of downloaded logs
        - name: scratch
          emptyDir: {sizeLimit: 10Gi}
        - name: config
          configMap: {name: memscal-config}
        - name: service-tls
          secret: {secretName: memscal-service-tls, defaultMode: 0440}
        - name: identity
          secret: {secretName: memscal-identity, defaultMode: 0440}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: memscal
  labels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
spec:
  # a node drain takes one instance at a time (its job is queued again for the others)
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: memscal, app.kubernetes.io/component: instance}
