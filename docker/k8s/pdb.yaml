apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: glfeat
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: glfeat
