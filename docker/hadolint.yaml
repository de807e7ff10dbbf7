# hadolint settings for docker/Dockerfile (tests/deploy/test_docker_files.py runs `hadolint --config` with this file).
failure-threshold: info
ignored:
  # Pinning apt package versions: the Ubuntu archive drops old versions, so pins break rebuilds; the base image tag
  # is the pin, and the only packages installed are python3 and python3-venv of that release.
  - DL3008
