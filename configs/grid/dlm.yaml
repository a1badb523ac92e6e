# Grid variant "DLM" (Table 3, first row): the masked-diffusion loss alone (eq. 1), with the default editor training
# (L_DLM on the masked positions, self-correction pairs: docs/autoedit.md; configs/grid/paper.yaml is the paper's form).
loss:
  use_dlm: true
  use_field: false
  use_sap: false
