# α-β-CROWN configuration for the corwa_platoon benchmark (vnnlib/corwa_platoon/) on CPU,
# with input-domain splitting (the queries have 2-5 inputs, so input BaB is the right tool).
#
# Every key is checked by tests/test_abcrown_config.py against corwa_crown/spec/abcrown_keys.txt,
# the keys of complete_verifier/arguments.py of github.com/Verified-Intelligence/alpha-beta-CROWN
# at commit 8250d5fbd530 (read 2026-12-18; the keys enhanced_bound_prop_method,
# enhanced_branching_method, enhanced_bound_patience and attack_patience of older releases are gone).
# Not run here: α-β-CROWN is not installable in this project's environment (not on PyPI).
#
# From the corwa-crown repository root, with ABCROWN a checkout of alpha-beta-CROWN:
#   all 71 instances (each instance's timeout is the third column of instances.csv, 120 s):
#     python ABCROWN/complete_verifier/abcrown.py --config configs/abcrown/corwa_platoon_cpu.yaml \
#         --root_path vnnlib/corwa_platoon
#   one instance (then the timeout is bab.timeout below, or --timeout):
#     python ABCROWN/complete_verifier/abcrown.py --config configs/abcrown/corwa_platoon_cpu.yaml \
#         --onnx_path vnnlib/corwa_platoon/onnx/relu_r0_lyapunov_1.onnx \
#         --vnnlib_path vnnlib/corwa_platoon/vnnlib/relu_r0_lyapunov_1_b0.vnnlib
# Results go to corwa_platoon_results.txt in the current directory.
general:
  device: cpu                       # general.device: cpu or cuda
  csv_name: instances.csv           # general.csv_name: VNN-COMP list (onnx,vnnlib,timeout) under --root_path
  enable_incomplete_verification: false   # general.enable_incomplete_verification: straight to input BaB
  loss_reduction_func: max          # general.loss_reduction_func (as in α-β-CROWN's ACAS Xu config)
  results_file: corwa_platoon_results.txt # general.results_file
solver:
  batch_size: 256                   # solver.batch_size: sub-boxes bounded per step (small: CPU)
  bound_prop_method: crown          # solver.bound_prop_method: CROWN bounds in the input-split BaB
bab:
  timeout: 120                      # bab.timeout: single-instance runs only (csv runs take instances.csv's)
  branching:
    method: sb                      # bab.branching.method: smart branching on the input box
    input_split:
      enable: true                  # bab.branching.input_split.enable: split inputs, not ReLUs
      sb_coeff_thresh: 0.01         # bab.branching.input_split.sb_coeff_thresh
attack:
  pgd_order: before                 # attack.pgd_order: most sat instances fall to PGD at once
  pgd_restarts: 1000                 # attack.pgd_restarts
