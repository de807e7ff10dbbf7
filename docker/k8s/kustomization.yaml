# GLFeat on Kubernetes: GPU replicas on any number of nodes behind a Service (and ingress-nginx for per-request
# balancing), each pod scraped by Prometheus (prometheus.yml here: pod discovery + docker/prometheus/rules.yml).
#   kubectl apply -k docker/k8s/
# Set the image to the one you pushed:  cd docker/k8s && kustomize edit set image glfeat=REGISTRY/glfeat:TAG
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
