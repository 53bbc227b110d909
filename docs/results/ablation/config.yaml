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
pretrained: crrl_mj/artifacts/driver.pt
causal_trained: runs/train/tjunction/checkpoints/last.pt
risk_model: runs/train/tjunction/causal_model.pkl
out: runs/eval_default
reward: causal
episodes_per_task: 0
holm_family: all
log_images: false
progress: true
