# `corra experiment` as a Kubernetes Indexed Job: 4 pods each run one shard
# (`--shard $JOB_COMPLETION_INDEX/4`, 0-based) into a shared volume, and a second Job merges
# the shards' folders once every shard has finished (docs/experiment.md).
#
#     kubectl apply -f deploy/examples/k8s_experiment_job.yaml
#     kubectl wait --for=condition=complete job/corra-experiment-merge --timeout=3h
#     kubectl logs job/corra-experiment-merge        # the merged tables
#
# Assumed: an image with the `corra` binary (a release build of this repository) on its
# PATH, and a storage class offering ReadWriteMany volumes. The shard count is
# `completions`, `parallelism` and every SHARDS value: keep them equal (the merge refuses
# an incomplete set). If the shards' Job fails, the merge waits: delete it.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: corra-experiment-results
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: corra-experiment-shards
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 6
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: corra:latest
          env:
            - name: SHARDS
              value: "4"
          resources:
            requests:
              cpu: "2"
          command: ["sh", "-c"]
          # JOB_COMPLETION_INDEX is set by the Job controller (0..completions-1). The
          # `.done` marker is written after corra succeeded, so the merge never reads a
          # shard that is still writing.
          args:
            - >-
              corra experiment --runs 40 --seed 1 --providers rules --threads 2
              --shard "$JOB_COMPLETION_INDEX/$SHARDS"
              --out "/results/shard-$JOB_COMPLETION_INDEX"
              && touch "/results/shard-$JOB_COMPLETION_INDEX.done"
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: corra-experiment-results
---
apiVersion: batch/v1
kind: Job
metadata:
  name: corra-experiment-merge
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      initContainers:
        # Jobs have no dependencies between them: wait for every shard's marker.
        - name: wait-for-shards
          image: corra:latest
          env:
            - name: SHARDS
              value: "4"
          command: ["sh", "-c"]
          args:
            - >-
              i=0; while [ "$i" -lt "$SHARDS" ]; do
              while [ ! -f "/results/shard-$i.done" ]; do sleep 30; done;
              i=$((i + 1)); done
          volumeMounts:
            - name: results
              mountPath: /results
      containers:
        - name: merge
          image: corra:latest
          env:
            - name: SHARDS
              value: "4"
          command: ["sh", "-c"]
          args:
            - >-
              dirs=""; i=0; while [ "$i" -lt "$SHARDS" ]; do
              dirs="$dirs /results/shard-$i"; i=$((i + 1)); done;
              corra experiment merge $dirs --out /results/merged
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: corra-experiment-results
