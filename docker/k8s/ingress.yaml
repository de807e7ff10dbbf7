# ingress-nginx balances each request over the ready pods (ewma: the least loaded by recent latency).
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: glfeat
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: 32m
    nginx.ingress.kubernetes.io/proxy-read-timeout: "60"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "60"
    nginx.ingress.kubernetes.io/load-balance: ewma
    nginx.ingress.kubernetes.io/proxy-next-upstream: error http_502 http_503 non_idempotent
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "2"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: glfeat
                port:
                  name: http
