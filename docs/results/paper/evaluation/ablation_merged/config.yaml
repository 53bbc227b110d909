conditions:
- A
- B
- C
- D
scenarios:
- straight
- roundabout
- tjunction
episodes: 20
max_steps: 500
seed: 0
workers: 2
recovery_timeout: 30
encoder_precision: mixed
recovery_rules: default
pretrained: crrl_mj/artifacts/driver.pt
causal_trained: runs/paper_experiment2/{scenario}/seed_{seed}/checkpoints/last.pt
risk_model: runs/paper_experiment2/{scenario}/seed_{seed}/causal_model.npz
out: runs/paper_experiment2_eval/ablation_merged
reward: causal
episodes_per_task: 0
holm_family: all
log_images: false
video: none
progress: true
seeds:
- 0
- 1
- 2
merged_from:
  base: runs/paper_experiment_eval/ablation
  replace: runs/paper_experiment2_eval/ablation
  replaced_scenarios:
  - roundabout
  base_models:
    causal_trained: runs/paper_experiment/{scenario}/seed_{seed}/checkpoints/last.pt
    risk_model: runs/paper_experiment/{scenario}/seed_{seed}/causal_model.npz
