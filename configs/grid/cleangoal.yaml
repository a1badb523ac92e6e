# Grid variant: masked-only L_DLM, and SAP with the clean goal given and not supervised (AutoEdit's condition at
# inference: the goal is decided and never edited; docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
  dlm_positions: masked
  sap_goal: clean
  sap_scatter: 0.0
  lambda_self: 0.0
