# Grid variant "paper's form": the full SFT objective (L_DLM, the field loss, SAP) exactly as the paper writes it:
# L_DLM on all 16 positions (eq. 1), SAP moving and supervising the goal (eqs. 6-9), no scatter, no self-correction
# pairs. The AutoEdit grid's first row (configs/grid_autoedit.yaml, docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
  dlm_positions: all
  sap_goal: perturbed
  sap_scatter: 0.0
  lambda_self: 0.0
