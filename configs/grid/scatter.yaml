# Grid variant: masked-only L_DLM, clean-goal SAP, and per-token scatter on the SAP input (the small independent
# errors drafts make, rather than SAP's coherent moves; docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
  dlm_positions: masked
  sap_goal: clean
  sap_scatter: 0.5
  sap_scatter_bins: 2.0
  lambda_self: 0.0
