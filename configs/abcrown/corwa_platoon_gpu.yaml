# α-β-CROWN configuration for the corwa_platoon benchmark (vnnlib/corwa_platoon/) on a GPU,
# with input-domain splitting (the queries have 2-5 inputs, so input BaB is the right tool).
#
# Run from α-β-CROWN's complete_verifier/ folder:
#   python abcrown.py --config /path/to/corwa-crown/configs/abcrown/corwa_platoon_gpu.yaml \
#       --root_path /path/to/corwa-crown/vnnlib/corwa_platoon
# or for one instance:
#   python abcrown.py --config .../corwa_platoon_gpu.yaml \
#       --onnx_path onnx/relu_r0_lyapunov_1.onnx --vnnlib_path vnnlib/relu_r0_lyapunov_1_b0.vnnlib
#
# Every key below was checked against complete_verifier/arguments.py of
# github.com/Verified-Intelligence/alpha-beta-CROWN (commit 4ff061572cc3, 2025): the
# "hierarchy" of each add_argument call gives the YAML path.  The input-split block
# follows the layout of that repository's exp_configs/vnncomp23/acasxu.yaml.
# Not run here: α-β-CROWN is not installed in this project's environment.
general:
  device: cuda                      # general.device: choices cpu / cuda
  csv_name: instances.csv           # general.csv_name: VNN-COMP instance list (onnx,vnnlib,timeout)
  root_path: ../../vnnlib/corwa_platoon   # general.root_path: folder holding instances.csv (override on the command line)
  enable_incomplete_verification: false   # general.enable_incomplete_verification: go straight to input BaB
  loss_reduction_func: max          # general.loss_reduction_func (as in the ACAS Xu input-split config)
  results_file: corwa_platoon_results.txt # general.results_file
solver:
  batch_size: 10000                 # solver.batch_size: sub-boxes bounded per step (large: GPU)
  bound_prop_method: crown          # solver.bound_prop_method: CROWN for the input-split BaB
  alpha-crown:
    iteration: 10                   # solver.alpha-crown.iteration
    share_alphas: true              # solver.alpha-crown.share_alphas
bab:
  timeout: 60                       # bab.timeout: seconds per instance (instances.csv also gives 60)
  branching:
    method: naive                   # bab.branching.method: naive = split the input box
    input_split:
      enable: true                  # bab.branching.input_split.enable: branch on inputs, not ReLUs
      enhanced_bound_prop_method: alpha-crown  # bab.branching.input_split.enhanced_bound_prop_method
      enhanced_branching_method: sb            # bab.branching.input_split.enhanced_branching_method: sb or naive
      enhanced_bound_patience: 20              # bab.branching.input_split.enhanced_bound_patience (s)
      attack_patience: 20                      # bab.branching.input_split.attack_patience (s)
      sb_coeff_thresh: 0.01                    # bab.branching.input_split.sb_coeff_thresh
attack:
  pgd_order: before                 # attack.pgd_order: most sat instances fall to PGD at once
  pgd_restarts: 10000               # attack.pgd_restarts
