# Grid credit form "composed" (paper eq. 15): RL credits the goal, drafting and AutoEdit transitions; an AutoEdit
# round's every decision of the commit rule, rewritten or kept (rl.edit_credit=decisions, docs/autoedit.md).
rl:
  credit_edit: true
  edit_credit: decisions
