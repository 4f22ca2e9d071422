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
    row.querySelector('.status').textContent =
      j.status + (j.queue_position ? ' (#' + j.queue_position + ' in line)' : '');
    row.querySelector('.progress').textContent = (j.progress.epoch || 0) + ' / ' + j.params.epochs;
    if (!['queued', 'running'].includes(j.status)) location.reload();
  }
  if (active) setTimeout(poll, 500);
}
const csrf = () => (document.cookie.match(/(?:^|; )csrf_token=([^;]+)/) || [])[1] || '';
const showError = async (r) => {
  const err = await r.json().catch(() => ({detail: r.statusText}));
  const p = document.getElementById('train-error'); p.hidden = false; p.textContent = err.detail;
};
document.addEventListener('click', async (e) => {
  if (e.target.matches('button.cancel')) {
    await fetch('/api/bc/jobs/' + e.target.dataset.job + '/cancel', {method: 'POST', headers: {'X-CSRF-Token': csrf()}});
  } else if (e.target.matches('button.retry')) {
    // A new job with the same request; it joins the queue (429: too many jobs already).
    const r = await fetch('/api/bc/jobs/' + e.target.dataset.job + '/retry', {method: 'POST', headers: {'X-CSRF-Token': csrf()}});
    if (r.ok) location.reload(); else await showError(r);
  }
});
poll();

document.getElementById('train').addEventListener('submit', async (e) => {
  e.preventDefault();
  const f = e.target;
  const body = {study_id: Number(f.study_id.value), epochs: Number(f.epochs.value),
    datasets: ['natural', 'guided'].filter((d) => f[d].checked),
    seeds: f.seeds.value.split(',').map((x) => Number(x.trim())).filter((x) => !Number.isNaN(x))};
  const r = await fetch('/api/bc/jobs', {method: 'POST', headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf()}, body: JSON.stringify(body)});
  if (r.ok) { location.reload(); return; }
  await showError(r);
});
