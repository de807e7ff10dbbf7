# GLFeat on Kubernetes: GPU replicas on any number of nodes behind a Service (and ingress-nginx for per-request
# balancing), each pod scraped by Prometheus (prometheus.yml here: pod discovery + docker/prometheus/rules.yml).
#   kubectl apply -k docker/k8s/
# Set the image to the one you pushed:  cd docker/k8s && kustomize edit set image glfeat=REGISTRY/glfeat:TAG
#
# API keys: every request but /healthz and /readyz needs `Authorization: Bearer <token>`. The pods mount the Secret
# glfeat-api-keys (key api-keys: the keys file, key ids and SHA-256 hashes only) read-only at /etc/glfeat/keys. It is
# deliberately not a resource here, so that applying this kustomization again never replaces the real keys with a
# placeholder (secret.yaml shows its shape); pods wait in ContainerCreating until it exists. Create it from a keys
# file made with `glfeat keys add` (which prints each new token once):
#   glfeat keys add prometheus --file api-keys > prometheus-token    # Prometheus's key: see prometheus.yml here
#   glfeat keys add alice --file api-keys                            # a client's key
#   kubectl create secret generic glfeat-api-keys -n glfeat --from-file=api-keys=./api-keys
# After `glfeat keys add|revoke`, update it in place; the pods re-read the file within a minute or two (the kubelet's
# sync), without a restart:
#   kubectl create secret generic glfeat-api-keys -n glfeat --from-file=api-keys=./api-keys \
#     --dry-run=client -o yaml | kubectl apply -f -
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: glfeat
resources:
  - namespace.yaml
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - ingress.yaml
images:
  - name: glfeat
    newName: glfeat
    newTag: gpu
