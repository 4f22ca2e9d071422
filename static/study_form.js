// The study form shows only the fields the chosen template reads (the server ignores the
// others too); without this script every field shows, each saying which template it is for.
const kind = document.getElementById('kind');
function showFields() {
  for (const el of document.querySelectorAll('#study-form [data-kinds]')) {
    // (style, not the hidden attribute: the form's labels are display: block)
    el.style.display = el.dataset.kinds.split(' ').includes(kind.value) ? '' : 'none';
  }
}
if (kind) { kind.addEventListener('change', showFields); showFields(); }
