# navrl config check deploy/configs/default.yaml
#
# Every navrl setting at its default. A "(paper: x)" above a key marks the LightNav-0 paper's
# value (sections "Task-Specific Terminal Rewards", "Optimization Details", "Model
# Architecture"); the other values are design choices for the embedded CPU default. Each
# value's unit follows it. Every key is optional: a config file lists only what it changes,
# and single values can be overridden as dotted keys (learner.grpo.lr=2.0e-6). The checks
# behind each value live in the modules of rl_service/config/; this file is its commented dump,
# regenerated (below this header) by
#   python -c "import rl_service.config as c; print(c.dump_config(c.NavrlConfig(), comments=True))"


transport:  # Zenoh session settings.
  # Root of every key: <ns>/alive/..., <ns>/status/...
  namespace: navrl  # unitless
  # Zenoh session mode; router only for `navrl router`.
  mode: peer  # unitless
  # Endpoints to connect to (a router).
  connect: ['tcp/127.0.0.1:7447']  # unitless
  # Endpoints to listen on; a router lists its own here.
  listen: []  # unitless
  # Multicast discovery; off so only explicit endpoints are used.
  multicast_scouting: false  # unitless
  # Env var with the fleet key: it seals every fleet message (weights and jobs are also signed
  # by the learner's own key pair, learner_public_key).
  shared_key_env: NAVRL_FLEET_KEY  # unitless
  # Seal every fleet message in an authenticated envelope (MAC under the fleet key over its
  # bytes, key and run id); false only to benchmark without it: any process on the network can
  # then forge jobs, results and status.
  authenticate: true  # unitless
  # Run id bound into every message MAC; messages of another run id do not open, even under
  # the same key. '' = the namespace.
  run_id: ''  # unitless
  # Hex Ed25519 public key of the learner (64 hex digits): weights and jobs must carry its
  # signature, so the fleet key alone cannot publish them. `navrl up` on the learner's host
  # fills it from <run_dir>/learner.pub; a host without the learner must be given that file's
  # contents. '' = the learner's (made by `navrl up`).
  learner_public_key: ''  # unitless
  # Learner only: file of its Ed25519 private key (hex, mode 0600) that signs weights and
  # jobs; '' = <run dir>/learner.key, made on first start.
  learner_key_file: ''  # unitless
  # A message sealed further than this from the receiver's clock is refused (clock skew plus
  # delivery delay); within it a replay is refused by sender sequence.
  replay_window_s: 120.0  # s
  # Period of each process's signed announcement (membership).
  announce_every_s: 1.0  # s
  # A process whose last signed announcement is older than this, or whose liveliness token
  # vanished, is no member (a token alone never makes one).
  member_timeout_s: 10.0  # s
  # PEM file of the CA that signs the routers' and clients' certificates (tls/ endpoints;
  # deploy/README.md); '' = no TLS settings.
  tls_root_ca: ''  # unitless
  # PEM certificate this process presents on tls/ links (listen and connect).
  tls_certificate: ''  # unitless
  # PEM private key of tls_certificate.
  tls_private_key: ''  # unitless
  # Mutual TLS: a listener refuses a peer without a certificate of tls_root_ca, and a client
  # presents its own.
  tls_mutual: true  # unitless
  # Router only: zenoh access control, default deny; the fleet's keys (<namespace>/**) only
  # over links whose TLS certificate common name is one of these hosts
  # (deploy/zenoh/router_acl.json5); () = off. Needs tls_mutual.
  acl_common_names: []  # unitless

tokens:  # The 5-token decision interface.
  # Pointing-grid rows H_g; the paper gives no value.
  grid_rows: 8  # count
  # Pointing-grid columns W_g; the paper gives no value.
  grid_cols: 8  # count
  # Action tokens per RVQ level (paper: 256).
  codebook_size: 256  # count
  # RVQ action tokens per decision (paper: 3).
  levels: 3  # count
  # Timestamp tokens, one per kept history frame.
  num_timestamps: 64  # count

rvq:  # Residual VQ action tokenizer.
  # Waypoints per action chunk (paper: 10).
  horizon: 10  # count
  # Residual codebooks (paper: 3).
  levels: 3  # count
  # Codewords per level (paper: 256).
  codebook_size: 256  # count
  # lambda of d_traj = ADE + lambda |dtheta - dtheta_hat| (paper: 0.3).
  lam: 0.3  # m/rad
  # Lloyd iterations per level of the greedy residual k-means pass.
  kmeans_iters: 20  # count
  # Rounds of joint re-encoding and refit of every level; 0 greedy.
  refine_rounds: 4  # count
  # Beam width of the joint search over levels (fit and encode).
  beam_width: 16  # count
  # Re-weight the fit towards mean distance (ADE) not mean square.
  irls: true  # unitless
  # Seed of the k-means initialisation.
  seed: 0  # unitless
  # Time between consecutive waypoints; the paper gives no value.
  dt: 0.2  # s
  # Single-level VADv2-style baseline K (paper: 4096).
  baseline_codebook_size: 4096  # count

history:  # Visual history compression.
  # Max sampling rate f_s^max; the paper gives no value.
  f_max: 1.0  # frames/decision step
  # Decay tau_s of f_s = f_max exp(-dT/tau_s); the paper gives no value.
  tau_s: 8.0  # decision steps
  # tau_p of stride max(1, floor(exp(dT/tau_p))); the paper gives no value.
  tau_p: 2.0  # decision steps
  # Most history frames kept besides the current view; the paper gives no value.
  max_frames: 8  # count
  # Cap on visual tokens per context (CPU default); the paper gives no value.
  visual_token_budget: 192  # tokens

policy:  # The policy model (built-in or Hugging Face).
  # navvlm: the built-in model; hf: a Qwen-VL from policy.hf.path.
  backend: navvlm  # unitless
  # Model size preset: tiny (tests), compact, small.
  preset: small  # unitless
  # Instruction bytes kept (longer ones are cut).
  max_instruction_bytes: 96  # tokens
  # Inference dtype (bfloat16 pays on CPUs with AMX).
  dtype: float32  # unitless
  hf:  # The Hugging Face backend.
    # Local model folder (Hugging Face format, safetensors) or a navrl HF checkpoint folder;
    # '' only with backend navvlm.
    path: ''  # unitless
    # cpu, cuda, cuda:N or auto (CUDA when available).
    device: auto  # unitless
    # Weights dtype for serving and training (float32 for exact CPU checks).
    dtype: bfloat16  # unitless
    # Frames are resized to this square side before the vision tower; a multiple of patch *
    # merge (32 for Qwen3-VL, 28 for Qwen2.5-VL).
    image_size: 224  # px
    # Instruction tokens kept (longer ones are cut).
    max_instruction_tokens: 64  # tokens
    # LoRA rank r; 0 = no adapters (full fine-tuning).
    lora_rank: 0  # count
    # LoRA scale alpha (the update is alpha / r * B A).
    lora_alpha: 32.0  # unitless
    # Dropout on the LoRA input.
    lora_dropout: 0.0  # unitless
    # Language-model modules that get adapters (the added tokens' rows always train).
    lora_targets: [q_proj, k_proj, v_proj, o_proj]  # unitless
    # Tests and smoke runs: when policy.hf.path does not exist, build a tiny random Qwen3-VL
    # there (image_size side, byte tokenizer; rl_service.policy.hf.tiny).
    tiny: false  # unitless

sim:  # Simulation and camera randomisation.
  # Rendered RGB width (CPU default; the paper streams 480).
  image_width: 96  # px
  # Rendered RGB height (CPU default; the paper streams 270).
  image_height: 96  # px
  # Sim time a decoded chunk runs before the next decision; the paper gives no value.
  decision_period: 1.0  # s
  # Base: differential-drive wheeled or holonomic legged-like.
  embodiment: wheeled  # unitless
  # SceneSimulator of the sim workers: 'mujoco' (the three tasks) or 'probe' (the known-answer
  # probe task of navrl bench learn: the frame fixes the correct turn).
  simulator: mujoco  # unitless
  # Horizontal FOV sampled per episode (paper: 90-130).
  fov_range: [90.0, 130.0]  # deg
  # Camera height sampled per episode (paper: 0.5-1.5).
  height_range: [0.5, 1.5]  # m
  # Camera pitch sampled per episode (paper: -15..15).
  pitch_range: [-15.0, 15.0]  # deg
  # Sample each episode's camera from fov_range, height_range and pitch_range (the paper's
  # randomisation); false: the embodiment's fixed camera. One setting for the sim workers,
  # navrl collect, navrl pool and navrl eval, so an episode seed is the same episode (and
  # first view) in each.
  randomize_camera: true  # unitless
  # Episode budget T0 (paper: 300).
  max_steps: 300  # decision steps
  # VLN starts where the target is in view at one of this many evenly spaced headings (paper,
  # INSIGHT-Bench: 4 inventory views); 0 = any start.
  vln_start_headings: 4  # count

rewards:  # Task-specific terminal rewards.
  vln:  # Instruction following, R_VLN.
    # Success if stopped within this distance (paper: 3.0).
    success_radius: 3.0  # m
    # Width sigma_d of the proximity kernel (paper: 3.0).
    sigma_d: 3.0  # m
    # The kernel is flat below this distance (paper: 2.0).
    d_clip: 2.0  # m
    # Charged when the budget ends with no stop (paper: 0.25).
    timeout_penalty: 0.25  # unitless
    # Budget T0 whose exhaustion is a timeout (paper: 300).
    t0: 300  # decision steps
  obj:  # Object goal navigation, R_OBJ.
    # Success if stopped within this distance (paper: 1.0).
    success_radius: 1.0  # m
    # Width sigma_d of the proximity kernel (paper: 3.0).
    sigma_d: 3.0  # m
    # The kernel is flat below this distance (paper: 1.0).
    d_clip: 1.0  # m
    # Weight of PL = d0/max(d0, l) on success (paper: 0.25).
    efficiency_bonus: 0.25  # unitless
    # Weight of the proximity kernel (paper: 0.25).
    proximity_weight: 0.25  # unitless
  evt:  # Embodied visual tracking, R_EVT.
    # Dead zone alpha_0 of the bearing factor c (paper: 0.14).
    alpha0: 0.14  # rad
    # Width sigma_alpha of c outside the dead zone (paper: 0.35).
    sigma_alpha: 0.35  # rad
    # Lower edge of the flat range band b (paper: 1.5).
    band_low: 1.5  # m
    # Upper edge of the flat range band b (paper: 3.0).
    band_high: 3.0  # m
    # Width of b closer than band_low (paper: 0.35).
    sigma_near: 0.35  # m
    # Width of b farther than band_high (paper: 1.0).
    sigma_far: 1.0  # m
    # Weight of the view quality q_t (paper: 0.7).
    w_quality: 0.7  # unitless
    # Weight of the plan match m_t (paper: 0.3).
    w_motion: 0.3  # unitless
    # Charged on a collision (paper: 0.5).
    collision_penalty: 0.5  # unitless
    # T0 of T_norm = max(T, T0) on an early end (paper: 300).
    t0: 300  # decision steps
    # Success needs the target at least this far (paper: 1).
    success_min_dist: 1.0  # m
    # Success needs the target at most this far (paper: 3).
    success_max_dist: 3.0  # m
    # Success needs |bearing| <= this; the paper gives no value.
    success_max_bearing: 0.52  # rad

inference:  # Inference server.
  # Most episodes decoded in one batch.
  max_batch: 64  # count
  # Longest a batch waits for workers whose episodes are under way.
  max_wait_ms: 50.0  # ms
  # Idle episode history caches are dropped after this.
  cache_timeout_s: 120.0  # s
  # Default RVQ tokens decoded per step, L in {1, 2, 3}.
  prefix_len: 3  # count
  # Sampling temperature of the fleet, the pool build and `eval --sample`; 0 decodes greedily.
  # The learner scores rollouts at the same temperature.
  temperature: 1.0  # unitless
  # How greedy decoding (`navrl eval`, the quickstart's evaluation) picks the coarse RVQ
  # token: argmax, or mbr, the L0 code of least expected trajectory distance d_traj under the
  # policy's L0 distribution (minimum Bayes risk).
  greedy_l0: argmax  # unitless
  # Most episodes whose frame history one server caches; a request that starts more is refused
  # (episodes idle past cache_timeout_s are dropped first).
  max_cached_episodes: 4096  # count
  # Longest instruction (UTF-8) a request may carry; the policy reads its first
  # policy.max_instruction_bytes.
  max_instruction_bytes: 1024  # bytes
  # Largest weight chunk a server accepts (the learner sends 4 MiB).
  max_weight_chunk_bytes: 8388608  # bytes
  # Verified weight chunks a server holds for unfinished versions (memory at most this x
  # max_weight_chunk_bytes); a version of more chunks is refused.
  max_weight_chunks_in_flight: 512  # count
  # Longest a simulator worker waits for an announced inference server and for its reply; then
  # the job fails as an infrastructure failure (retried with backoff, never the seed's fault).
  request_timeout_s: 60.0  # s
  # Most requests one server holds waiting for a batch; a request past it gets an immediate
  # 'server busy' error reply (the job fails as an infrastructure failure and is retried with
  # backoff), never an unbounded wait.
  max_queued_requests: 1024  # count
  # Unfinished weight versions a server assembles at once; a new one evicts the one that
  # gained a chunk least recently.
  max_weight_versions_in_flight: 2  # count

learner:  # GRPO learner.
  grpo:  # GRPO objective and batch shape.
    # Rollouts G per episode seed (paper: 8).
    group_size: 8  # count
    # Seeds B per iteration, distinct scenes (paper: 32).
    batch_seeds: 32  # count
    # Clip range epsilon of the surrogate (paper: 0.2).
    clip_eps: 0.2  # unitless
    # KL weight beta to the frozen SFT policy (paper: 0.01).
    kl_beta: 0.01  # unitless
    # Learning rate (paper: 1e-6).
    lr: 1.0e-06  # unitless
    # eps of A = (R - mean) / (std + eps) (paper: 1e-6).
    adv_eps: 1.0e-06  # unitless
    # Cap of event-stratified decisions per episode.
    decisions_per_episode: 32  # decision steps
    # Optimisation passes over each iteration's samples.
    epochs: 1  # count
    # Gradient-norm clip; the paper gives no value.
    max_grad_norm: 1.0  # unitless
    # Weight of a kept decision in the loss: 'inverse_inclusion' (1 / P(kept), so the capped
    # subset is an unbiased estimate of the whole episode) or 'none' (the paper's plain
    # subset: an episode contributes min(T, cap) / T of its score).
    decision_weights: inverse_inclusion  # unitless
    # Mask the RVQ tokens of a stop decision (the simulator ignores them) out of the
    # surrogate, ratio and KL; False credits all 5 tokens as the paper.
    stop_mask: true  # unitless
    # Weights of the token groups (pointing, L0, L1, L2) in the surrogate (the KL term keeps
    # every token); all 1 is the paper's token-level mean.
    token_weights: [1.0, 1.0, 1.0, 1.0]  # unitless
    # A = (R - mean) / (std + eps) ('std', the paper) or R - mean ('none', Dr. GRPO).
    advantage_norm: std  # unitless
    # Dynamic sampling (DAPO): groups whose rewards are all equal are replaced by more seeds
    # from the pool until the update has batch_seeds informative groups.
    refill: false  # unitless
    # Refill bound: at most this many times batch_seeds seeds rolled out per iteration.
    refill_max_factor: 3.0  # unitless
    # Control arm: permute the advantages at random within each group (the same noise and KL
    # drift as GRPO, no signal). Never for real training.
    placebo: false  # unitless
    # Correction of rollouts served by older weights (learner.max_staleness): 'decoupled'
    # (AReaL: clip around the proximal policy, the weights before this update, and weight
    # each token by pi_prox / pi_behaviour, tokens above behaviour_cap left out),
    # 'truncated_is' (the same clip, the weight truncated at behaviour_cap, as verl's TIS),
    # 'none' (the clip around the behaviour policy, no proximal forward pass); 'auto' is
    # 'decoupled' when max_staleness >= 1, else 'none'.
    off_policy: auto  # unitless
    # Cap C of the behaviour weight pi_prox / pi_behaviour (off_policy decoupled or
    # truncated_is). With clip_eps 0.2 the drift the trust region allows over 2 versions is
    # (1.2)^2 = 1.44 < 2, so only outliers reach the cap (verl suggests 1.5-5).
    behaviour_cap: 2.0  # unitless
  pool:  # Difficulty-binned episode pool.
    # Candidate episodes scored to build the pool.
    candidates: 256  # count
    # Rollouts K per candidate; successes pick the bin.
    rollouts_per_candidate: 8  # count
    # Pool share of mixed episodes (they dominate).
    share_mixed: 0.8  # unitless
    # Pool share of always-solved episodes.
    share_always: 0.1  # unitless
    # Pool share of never-solved episodes.
    share_never: 0.1  # unitless
  sft:  # Expert data, SFT and DAgger.
    # Oracle episodes collected per task family; the paper gives no value.
    episodes_per_task: 300  # count
    # Train scenes the episodes spread over.
    train_scenes: 40  # count
    # Largest share of stop samples in the mixture (paper: 2%).
    stop_cap: 0.02  # unitless
    # Largest share of one L0 trajectory cluster (paper: 5%).
    cluster_cap: 0.05  # unitless
    # Samples per optimiser step.
    batch_size: 32  # count
    # Length of a packed training row (sequence packing).
    pack_len: 1024  # tokens
    # Backpropagate into the vision encoder through history frames too; False encodes them
    # without gradients (every current view still trains the encoder).
    history_grad: true  # unitless
    # AdamW learning rate; the paper gives no value.
    lr: 0.0003  # 1/step
    # Optimiser steps at most.
    max_steps: 4000  # count
    # Wall-clock budget of one SFT run; stops early when spent.
    time_budget_min: 25.0  # min
    # Supervise the pointing tokens; False is the paper's ablation.
    pointing: true  # unitless
    # Minutes of training between saves of the resume state (<out>.resume/: weights,
    # optimiser, sampler); a rerun of the same command resumes from it. 0: never.
    checkpoint_min: 5.0  # min
    # Stop prior of the saved policy: 'capped' keeps the stop logit as trained on the capped
    # mixture; 'natural' shifts it by the log-odds of the uncapped stop share over the
    # trained share (logit adjustment), so decoding sees the stop as often as episodes end;
    # 'expert' takes the uncapped share of the oracle's episodes alone (DAgger episodes left
    # out; the same as 'natural' on expert data).
    stop_prior: natural  # unitless
    # DAgger rounds after the first SFT.
    dagger_rounds: 0  # count
    # Policy episodes per task family per DAgger round.
    dagger_episodes: 60  # count
    # Wall-clock budget of the training of one DAgger round.
    dagger_budget_min: 8.0  # min
    # Peak learning rate of a DAgger round.
    dagger_lr: 0.0003  # 1/step
    # DAgger rollouts decode greedily as evaluation does; False samples.
    dagger_greedy: true  # unitless
    # Seed of data collection and training.
    seed: 0  # unitless
  distributed:  # Data-parallel learner ranks (torch.distributed).
    # Learner ranks (processes) on this host; --nproc overrides.
    nproc: 1  # count
    # torch.distributed backend of the gradient all-reduce: 'auto' is NCCL where CUDA is
    # available, gloo otherwise (the rollouts always travel over gloo).
    backend: auto  # unitless
    # A collective of an update (gradients, statistics) not complete in this long fails
    # every rank (a rank that hangs); a rank that dies fails the others at once.
    timeout_s: 300.0  # s
    # Longest wait of ranks 1..N-1 for the next iteration's rollouts (or SFT's DAgger data)
    # while rank 0 collects them; must outlast an iteration's collection.
    wait_timeout_s: 7200.0  # s
  # Where each metrics row goes besides metrics.jsonl (step = iteration): 'tensorboard' (event
  # files in the run folder; the tensorboard package), 'wandb' (learner.wandb; the wandb
  # package); [] = none.
  trackers: [tensorboard]  # unitless
  wandb:  # Weights & Biases run (trackers: [wandb]).
    # W&B project of the run.
    project: navrl  # unitless
    # W&B entity (user or team); '' = the logged-in account's default.
    entity: ''  # unitless
    # Display name of the W&B run; '' = the run folder's name.
    name: ''  # unitless
    # 'online' streams to the W&B server (needs `wandb login`); 'offline' writes the run
    # under <run_dir>/wandb for `wandb sync`. WANDB_MODE in the environment wins.
    mode: online  # unitless
  # GRPO iterations to run; the paper gives no value.
  iterations: 100  # count
  # Iterations between checkpoints.
  checkpoint_every: 10  # count
  # Seed of the GRPO run: pool sampling and the decision subsets.
  seed: 0  # unitless
  # Bounded staleness eta of asynchronous GRPO: rollouts keep running while the learner
  # updates, and a group is trained at version v only if its oldest decision was served by
  # version >= v - eta (older groups are discarded and counted); 0 is the synchronous loop
  # (collect, update, publish).
  max_staleness: 0  # policy versions
  # A rollout job not back this long after dispatch is sent again.
  job_timeout_s: 300.0  # s
  # Failed attempts (a worker's report of a seed or worker failure, or a timeout while
  # inference servers were up) after which a job is dropped from its iteration; a seed dropped
  # after a failure of its own is not drawn again.
  max_job_attempts: 3  # count
  # Wait before resending a job after an infrastructure failure (no inference server, a server
  # error, a timeout while none was up); doubled per retry. Never an attempt of the seed.
  infra_backoff_s: 2.0  # s
  # Longest wait between infrastructure retries of a job.
  infra_backoff_max_s: 60.0  # s
  # Infrastructure retries after which a job is dropped from its iteration (its seed is never
  # quarantined for them).
  max_infra_retries: 30  # count
  # Least time between republishing the current weights to an announced inference server that
  # serves another (run, epoch, version).
  republish_every_s: 5.0  # s

fleet:  # Processes to launch.
  # Simulator worker processes.
  num_sim_workers: 2  # count
  # Inference server processes.
  num_infer_servers: 1  # count
  # Run folder: checkpoints, metrics, plots.
  run_dir: runs/default  # unitless
  # Endpoint this host's navrl router listens on.
  router: 'tcp/127.0.0.1:7447'  # unitless
  # SFT policy checkpoint served first and used as the KL reference.
  sft_checkpoint: ''  # unitless
  # RVQ tokenizer file for the workers.
  tokenizer: ''  # unitless
  # Episode pool file (navrl pool).
  pool: ''  # unitless
  # Largest group a simulator worker runs (a job's group_size and its members; each member is
  # a simulator kept resident): a larger job is refused.
  max_group_size: 16  # count
  # The roles `navrl up` starts on this host (a subset): router, infer (inference servers),
  # workers, learner.
  roles: [router, infer, workers, learner]  # unitless
  # Short name of this host; set, every program name and process id is prefixed `<host>-`
  # (hostb-worker0), so ids are unique across hosts. '' = none.
  host: ''  # unitless
  # Endpoints of other hosts' routers this host's router connects to.
  router_connect: []  # unitless
  # A supervised program that exits sooner after its start failed to start (supervisord's
  # startsecs): it must outlast the start-up (imports, loads, router wait; measured in
  # rl_service/app/fleet/launch.py).
  startsecs: 10  # s
  # Failed starts in a row after which a program is FATAL (not restarted).
  startretries: 3  # count
  # `navrl up` waits at most this long for every program to write its start line (or go
  # FATAL); one that has not by then fails the up, which stops the fleet.
  ready_timeout_s: 180.0  # s
  # What `navrl up` starts the programs under: supervisord on this host, or ray (actors on a
  # Ray cluster, placed by fleet.ray; extra [ray]).
  launcher: supervisord  # unitless
  ray:  # Ray placement (fleet.launcher: ray).
    # Ray cluster to join: '' = $RAY_ADDRESS, else the cluster running on this host (`ray
    # start --head` first; navrl never starts one, as a cluster started by `navrl up` would
    # end with it).
    address: ''  # unitless
    # Ray namespace of the run's supervisor actor (navrl-fleet-<run id>).
    namespace: navrl  # unitless
    # Resources of the router's actor; [] = the role's default (1 CPU).
    router: []  # unitless
    # Resources of each inference server's actor; [] = the role's default (1 CPU, and 1 GPU
    # when policy.hf.device is cuda).
    infer: []  # unitless
    # Resources of each simulator worker's actor; [] = the role's default (1 CPU).
    workers: []  # unitless
    # Resources of the learner's actor; [] = the role's default (1 CPU, and 1 GPU when
    # policy.hf.device is cuda).
    learner: []  # unitless
    # `navrl down` waits this long for a program to exit after SIGINT, then kills it
    # (SIGKILL).
    stop_timeout_s: 30.0  # s
