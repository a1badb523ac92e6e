# Grid credit form "changed": composed credit (goal, drafting and AutoEdit) with eq. 17's indicator as written: an
# AutoEdit round is credited where it rewrote a token only, never where it kept one (docs/autoedit.md).
rl:
  credit_edit: true
  edit_credit: changed
