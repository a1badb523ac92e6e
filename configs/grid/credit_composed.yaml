# Grid credit form "composed" (paper eq. 15): RL credits the goal, drafting and AutoEdit transitions.
rl:
  credit_edit: true
