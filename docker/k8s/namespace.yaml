apiVersion: v1
kind: Namespace
metadata:
  name: glfeat
  labels:
    app.kubernetes.io/part-of: glfeat
