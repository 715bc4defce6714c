apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [redis.yaml, deployment.yaml, service.yaml, hpa.yaml, pdb.yaml]
