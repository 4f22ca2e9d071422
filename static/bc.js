// Follow running jobs: the state lives on the server, so a reload shows the same progress.
async function poll() {
  const rows = document.querySelectorAll('#jobs tr[data-job]');
  let active = false;
  for (const row of rows) {
    if (!['queued', 'running'].includes(row.dataset.status)) continue;
    active = true;
    const r = await fetch('/api/bc/jobs/' + row.dataset.job);
    if (!r.ok) continue;
    const j = await r.json();
    row.dataset.status = j.status;
    row.querySelector('.status').textContent = j.status;
    row.querySelector('.progress').textContent = (j.progress.epoch || 0) + ' / ' + j.params.epochs;
    if (!['queued', 'running'].includes(j.status)) location.reload();
  }
  if (active) setTimeout(poll, 500);
}
document.addEventListener('click', async (e) => {
  if (!e.target.matches('button.cancel')) return;
  await fetch('/api/bc/jobs/' + e.target.dataset.job + '/cancel', {method: 'POST'});
});
poll();
