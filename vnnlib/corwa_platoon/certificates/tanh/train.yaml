train:
  seed: 0
  n_samples: 4000
  val_fraction: 0.2
  batch_size: 250
  lr: 0.003
  lr_decay: 0.95
  epochs: 10
  max_rounds: 20
  cex_variants: 20
  cex_sigma: 0.02
  cex_per_query: 32
  buffer_cap: 20000
  buffer_batch: 256
  attack_samples: 4096
  attack_restarts: 16
  attack_steps: 30
  verify_timeout: 900.0
  verify_max_boxes: 150000
  final_max_boxes: 150000
  final_timeout: 900.0
  final_budget: 3600.0
  time_budget: 3600.0
  cooperative: true
  train_policy: true
  verify_first: false
  freeze_certified: true
  early_stop: true
  lazy_verify: true
  threads: 1
  progress: true
  fixed_parameters:
  - V.*.R.weight
  - Lambda.*
  - delta.*
  near_margin: 1.0
  bab:
    max_multi_split: 4
    attack_every: 8
  loss:
    sigma_ctrl: 0.05
    sigma_clf: 1.0
    sigma_cbf: 1.0
    cex_weight: 1.0
    margins:
      lyapunov: 0.001
      barrier: 0.0005
      barrier_init: 0.02
      barrier_unsafe: 0.01
      domain: 0.05
      init_level: 0.01
      goal: 0.01
    scales:
      lyapunov: 0.01
      barrier: 0.01
      goal: 0.05
      init_level: 0.05
prior:
  lyapunov: true
  kind: modal
  V_scale: 1.0
  phi_scale: 0.01
  marginal_scale: 0.3
  modal_slack: 0.02
  modal_delta_floor: 0.03
export:
  onnx: true
  reverify_onnx: false
  instance_timeout: 120.0
