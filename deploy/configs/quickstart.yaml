# navrl quickstart --config deploy/configs/quickstart.yaml
#
# The embedded CPU default, stage by stage:
#   navrl collect --config deploy/configs/quickstart.yaml --out runs/quickstart/data --workers 2
#   navrl fit-tokenizer --config deploy/configs/quickstart.yaml --data runs/quickstart/data --out runs/quickstart/data/rvq.safetensors
#   navrl sft --config deploy/configs/quickstart.yaml --data runs/quickstart/data --tokenizer runs/quickstart/data/rvq.safetensors --out runs/quickstart/sft.safetensors --workers 3  # SFT + 1 DAgger round
#   navrl eval --config deploy/configs/quickstart.yaml --checkpoint runs/quickstart/sft.safetensors --tokenizer runs/quickstart/data/rvq.safetensors --split val-unseen --out runs/quickstart/eval_sft
#   navrl pool --config deploy/configs/quickstart.yaml --checkpoint runs/quickstart/sft.safetensors --tokenizer runs/quickstart/data/rvq.safetensors --out runs/quickstart/pool.json --workers 2
#   navrl quickstart --config deploy/configs/quickstart.yaml   # the fleet, GRPO, eval before / after (reuses the above)
#
# 900 oracle episodes per task family over 300 train scenes (~36k samples, ~6 min with 3
# workers on 2 cores), then 28 minutes of SFT of the compact policy (1.1 M parameters: on
# a 2-core CPU it sees ~3x the samples of the small preset in the same time, which is what
# moved the held-out loss in side-by-side 6-minute runs; max_steps is raised so the budget,
# not the step cap, ends it). History frames are encoded without
# gradients (the current view still trains the encoder); rows pack two samples.
# The saved policy's stop logit is shifted from the 2%-capped stop prior to the natural
# one (learner.sft.stop_prior: natural; +0.98 on this data): greedy val-unseen mean SR 1.1%
# with the capped prior, 7.8% with the natural one (VLN 0 -> 16.7%; episodes drawn before
# VLN starts had to see the landmark). With INSIGHT-Bench's VLN starts (the landmark in view
# at one of 4 headings; 4904 steps, 60 episodes per family): VLN 20.0% (33% / 7% starting
# under / over 5 m from the goal; uniform-random tokens 10%), ObjectNav 5.0% (seen 13%,
# synonym and unseen 0%; 2/3 of its goals cannot be seen from the start spot), tracking 0%
# (half the episodes end on a collision with furniture, a quarter lose the target). Mean
# 8.3%; trained without pointing tokens 5.0% (VLN 13.3, ObjectNav 1.7, tracking 0).
# With EVT-Bench's tracking starts (behind the target, a clear line to it) and a tracking
# expert whose speed reads the visible gap, not the target's walking speed (5506 steps):
# VLN 20.0, ObjectNav 3.3, tracking 3.3% (mean 8.9%; uniform-random 8.3 / 1.7 / 0);
# with --set inference.greedy_l0=mbr 16.7 / 1.7 / 13.3% (mean 10.6%).
# One DAgger round after it (the policy drives 150 new train episodes per family greedily,
# the oracle labels every state it visits, +6.2k samples; 8 more minutes of training at
# lr 3e-4): VLN 26.7, ObjectNav 5.0, tracking 8.3% (mean 13.3%; collisions 47 -> 33%).
# That is 36 minutes of training in all. (Before DAgger data kept the oracle's stop labels
# where the policy drove on: 28.3 / 5.0 / 8.3%, mean 13.9%; and 18 min of SFT, 11.1%, then
# two 6-minute rounds, 4.4 / 4.4%, the policy stopping less each round.) A second 8-minute
# round with the fix: 11.1% (VLN 26.7 -> 20.0, tracking 8.3 -> 10.0): the aggregate's stop
# share falls each round, so the preset keeps one. (Shifting the stop logit to the oracle
# episodes' own stop share, learner.sft.stop_prior=expert: 12.2% after one round, 11.1% after
# two.) Within 30 minutes, the same expert data: 22 min of SFT 11.7% (VLN 20.0, ObjectNav 6.7,
# tracking 8.3), then one 8-minute round 8.3% (VLN 13.3): one round moved the mean by -3.4
# and +4.4 points in two runs; SFT here varies by several points from run to run.
#
# GRPO on CPU: a 900-candidate pool (300 per family, one per train scene; K = 4 rollouts
# each, ~14 min in one process per family; 89-100 mixed episodes), then 30
# iterations of 8 seeds x 4 rollouts over 2 simulator workers and one inference server; a
# 60-decision budget (oracle episodes take 11-20). lr 1e-5 (paper: 1e-6, for a large VLM):
# with one AdamW step per 32-episode iteration, 5e-5 drove the KL to the SFT policy to 0.23
# in 20 iterations and greedy mean SR from 7.8% to 1.1%. A 64-candidate pool (9 mixed
# episodes, each revisited ~20 times) gave 7.8% -> 5.6% (30 episodes per family, mean of 3
# seeds), this pool 7.8% -> 8.5%, but on 60 episodes per family 6.7% -> 5.9%: GRPO at this
# batch size does not yet improve on SFT here (VLN loses most). Sampling the rollouts at
# inference.temperature 0.5 (G 8, 16 iterations; another SFT checkpoint, 4.4% on 60
# episodes) did not either: 2.8 / 2.8 / 3.9% over 3 seeds, with more tracking collisions.
# Why (measured with the learner's grad_signal / grad_noise, see README "Is the batch big
# enough?"): the gradient the groups share is not distinguishable from zero at 8 or at 32
# seeds per update (noise ~10 per group; noise scale >= ~90 groups), so each update is
# mostly noise; the paper's B 32 x G 8 (12 iterations) gave 4.4% -> 2.8% too, and the
# 5052-step checkpoint with a 300-candidate pool 3.9% -> 2.2 / 5.0 / 2.8% (60 episodes).
# With INSIGHT-Bench's VLN starts (300-candidate pool, 57 mixed): 8.3% -> 6.1 / 7.8 / 6.1%.
# With the tracking change above (pool 64 mixed): 8.9% -> 10.0 / 6.1 / 7.2% greedy, and
# 10.6% -> 11.1 / 11.1 / 9.4% with greedy_l0=mbr. From the 13.9% DAgger checkpoint (pool
# 72 mixed): 11.7 / 11.1 / 10.6% (tracking +1-2 episodes of 60, VLN -3 to -6). From this
# preset's checkpoint (13.3%, pool 61 mixed): 12.8 / 12.2 / 7.8% (mean 10.9%); measured noise
# scale 164 groups in seed 0 (signal not above 0 in seeds 1 and 2), so 8 groups per update
# give a signal-to-noise ratio near 0.05. One seed of 180 iterations at lr 5e-6: 12.2%
# (its sampled pool reward 0.43 -> 0.65; noise scale over the run ~3000 groups).
policy:
  preset: compact
sim:
  max_steps: 60
rewards:
  vln: {t0: 60}
history:
  max_frames: 4
learner:
  sft:
    episodes_per_task: 900
    train_scenes: 300
    time_budget_min: 28.0
    max_steps: 20000  # the time budget ends training (~6000 steps on 2 cores), not this cap
    lr: 1.0e-3
    history_grad: false
    pack_len: 320
    dagger_rounds: 1
    dagger_episodes: 150
    dagger_budget_min: 8.0
    dagger_lr: 3.0e-4
  iterations: 30
  checkpoint_every: 5
  grpo: {group_size: 4, batch_seeds: 8, lr: 1.0e-5, decisions_per_episode: 16}
  pool: {candidates: 900, rollouts_per_candidate: 4}
fleet:
  run_dir: runs/quickstart
