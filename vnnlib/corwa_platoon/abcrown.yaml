# α-β-CROWN configuration for this benchmark folder (written by corwa-crown; every key
# checked against corwa_crown/spec/abcrown_keys.txt, which names the α-β-CROWN commit).
# All instances (each instance's timeout is the third column of instances.csv):
#   python ABCROWN/complete_verifier/abcrown.py --config FOLDER/abcrown.yaml --root_path FOLDER
# One instance (then the timeout is bab.timeout, 360 s unless given):
#   python ABCROWN/complete_verifier/abcrown.py --config FOLDER/abcrown.yaml \
#       --onnx_path FOLDER/ONNX --vnnlib_path FOLDER/VNNLIB --timeout 120
# ABCROWN is a checkout of github.com/Verified-Intelligence/alpha-beta-CROWN, FOLDER this folder.
general:
  device: cpu
  csv_name: instances.csv
  enable_incomplete_verification: false
  loss_reduction_func: max
  results_file: abcrown_results.txt
solver:
  batch_size: 256
  bound_prop_method: crown
bab:
  branching:
    method: sb
    input_split:
      enable: true
      sb_coeff_thresh: 0.01
attack:
  pgd_order: before
  pgd_restarts: 1000
