# Grid credit form "draft" (the ablation of section 4.4): RL credits drafting only; AutoEdit runs in the rollout
# but its transitions carry no gradient.
rl:
  credit_edit: false
