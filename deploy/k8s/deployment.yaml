apiVersion: apps/v1
kind: Deployment
metadata:
  name: cac-server
  labels:
    app.kubernetes.io/name: cac-server
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: cac-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cac-server
    spec:
      # preStop (3 s) + CAC_SHUTDOWN_DRAIN_SECS (5) + CAC_SHUTDOWN_GRACE_SECS (10) < 30.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: cac-server
          image: ghcr.io/example/cac-server:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
            - name: grpc
              containerPort: 50051
            - name: admin
              containerPort: 9090
          envFrom:
            - configMapRef:
                name: cac-server
            - secretRef:
                name: cac-server
          env:
            # The fleet view names each replica by its pod.
            - name: CAC_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          lifecycle:
            # Lets the endpoint removal reach every load balancer before the server starts its own drain.
            preStop:
              sleep:
                seconds: 3
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /srv/cac/data
            - name: fleet-models
              mountPath: /srv/cac/fleet-models
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          emptyDir: {}
        - name: fleet-models
          emptyDir: {}
        - name: tmp
          emptyDir: {}
