"""The numberline task: env.py, its tree, its VLM prompt and task.json (see cerl_deploy.tasks.registry)."""
