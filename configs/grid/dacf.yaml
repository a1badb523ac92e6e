# Grid variant "+ DACF" (Table 3): L_DLM plus the drivable-area cost field loss (eqs. 10-11), with the default editor
# training (docs/autoedit.md).
loss:
  use_dlm: true
  use_field: true
  use_sap: false
