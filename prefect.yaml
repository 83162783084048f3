# The deployment `bihil/full-pipeline` for a Prefect work pool of type `process`, so it runs on whichever
# machine runs a worker of that pool (README, "The deployment"):
#
#   export PREFECT_API_URL=http://<server>:4200/api              # the Prefect server both sides talk to
#   .venv/bin/prefect work-pool create bihil-process --type process
#   .venv/bin/prefect --no-prompt deploy --all                    # from the repository root: registers it
#   .venv/bin/prefect worker start --pool bihil-process            # on the machine that runs it, in its clone
#   .venv/bin/prefect deployment run bihil/full-pipeline --params '{"overrides": ["profile=test"]}' --watch
#
# The worker runs each flow run as a subprocess of its own Python (the repository's .venv) in the directory it
# was started in: the repository root, where `flows/pipeline.py` and `conf/` are. No code is pushed or pulled;
# the worker's machine has the repository checked out and installed (scripts/bootstrap.sh).
name: bihil
prefect-version: 3.9.4

build: null
push: null
pull: null

deployments:
  - name: full-pipeline
    description: "record -> ... -> evaluate for one task; parameter `overrides`: Hydra overrides"
    entrypoint: flows/pipeline.py:bihil
    parameters:
      overrides: []
    work_pool:
      name: bihil-process
      job_variables:
        env:
          MUJOCO_GL: egl  # headless rendering, as scripts/pipeline.sh sets it
