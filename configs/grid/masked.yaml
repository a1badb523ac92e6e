# Grid variant: the paper's form with L_DLM on the masked positions only (a visible position's target is its input,
# which teaches the model to copy what it sees; docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
  dlm_positions: masked
  sap_goal: perturbed
  sap_scatter: 0.0
  lambda_self: 0.0
