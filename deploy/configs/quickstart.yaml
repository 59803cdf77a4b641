# navrl sft --config deploy/configs/quickstart.yaml --data runs/quickstart/data --tokenizer runs/quickstart/data/rvq.safetensors --out runs/quickstart/policy.safetensors
#
# The embedded CPU default: the small policy preset, ~300 oracle episodes per task family,
# SFT for 13 minutes, then one DAgger round (40 policy episodes per task, relabelled by the
# oracle) and 13 more minutes of training on the aggregate. Everything else at its default.
policy:
  preset: small
learner:
  sft:
    episodes_per_task: 300
    time_budget_min: 13.0
    dagger_rounds: 1
    dagger_episodes: 40
