# The shape of the Secret the pods read their API keys from: key api-keys = the keys file, one
# '<key-id> <sha256-hex of the token>' per line (hashes only, never tokens). The placeholder below holds no key, so a
# pod serving it answers 401 to every request that needs one. Not part of kustomization.yaml: make the real one from
# your keys file instead (see there), so that re-applying the manifests never replaces it:
#   glfeat keys add prometheus --file api-keys > prometheus-token
#   glfeat keys add alice --file api-keys
#   kubectl create secret generic glfeat-api-keys -n glfeat --from-file=api-keys=./api-keys
apiVersion: v1
kind: Secret
metadata:
  name: glfeat-api-keys
  labels:
    app.kubernetes.io/name: glfeat
type: Opaque
stringData:
  api-keys: |
    # placeholder: no keys; replace this Secret with one made from your keys file (glfeat keys add)
