# In-cluster address of all ready replicas (pods failing /readyz are left out). kube-proxy balances connections,
# not requests: clients with long keep-alive connections should go through the Ingress (ingress.yaml) or use the
# client's multi-URL mode against the pods.
apiVersion: v1
kind: Service
metadata:
  name: glfeat
  labels:
    app.kubernetes.io/name: glfeat
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: glfeat
  ports:
    - name: http
      port: 80
      targetPort: http
