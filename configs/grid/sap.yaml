# Grid variant "+ SAP" (Table 3): L_DLM, the field loss and structure-aware perturbations (eqs. 7-9), the full
# SFT objective with the default editor training (docs/autoedit.md); the grid's RL cells start from it (grid.rl_from).
loss:
  use_dlm: true
  use_field: true
  use_sap: true
