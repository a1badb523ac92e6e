# Grid variant "DLM" (Table 3, first row): the masked-diffusion loss alone (eq. 1).
loss:
  use_dlm: true
  use_field: false
  use_sap: false
