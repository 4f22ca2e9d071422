// The study form shows only the fields the chosen template reads (the server ignores the
// others too); without this script every field shows, each saying which template it is for.
// The form has `novalidate`: the server checks every field at once and answers each error in
// words beside its field, where the browser's own check stops at the first and says it in its
// own phrases.
const kind = document.getElementById('kind');
function showFields() {
  for (const el of document.querySelectorAll('#study-form [data-kinds]')) {
    // (style, not the hidden attribute: the form's labels are display: block)
    el.style.display = el.dataset.kinds.split(' ').includes(kind.value) ? '' : 'none';
  }
}
if (kind) { kind.addEventListener('change', showFields); showFields(); }
