# Grid variant: masked-only L_DLM, clean-goal SAP with per-token scatter, and self-correction pairs (the model's
# own one-step drafts of the DLM block, with the clean goal, as inputs; the expert as target; docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
  dlm_positions: masked
  sap_goal: clean
  sap_scatter: 0.5
  sap_scatter_bins: 2.0
  lambda_self: 0.5
