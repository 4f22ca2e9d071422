// The session page's timeline section: reloaded from the server when the runner moves on
// (the status or the trial count changes), so durations and the "Next participant" button
// appear without a page reload.
(function () {
  const box = document.getElementById('timeline');
  const status = document.getElementById('status');
  const progress = document.getElementById('progress');
  if (!box || !status) return;
  let last = '';
  let pending = null;
  async function reload() {
    const key = status.textContent + '|' + (progress ? progress.textContent : '');
    if (key === last) return;
    last = key;
    try {
      const r = await fetch('/sessions/' + box.dataset.session + '/timeline', { headers: { Accept: 'text/html' } });
      if (!r.ok) return;
      const html = await r.text();
      const doc = new DOMParser().parseFromString(html, 'text/html');
      const fresh = doc.getElementById('timeline');
      const now = document.getElementById('timeline');
      if (fresh && now) now.replaceWith(fresh);
    } catch (e) { /* offline for a moment: the next change tries again */ }
  }
  last = status.textContent + '|' + (progress ? progress.textContent : '');
  const watch = new MutationObserver(function () {
    clearTimeout(pending);
    pending = setTimeout(reload, 300);
  });
  watch.observe(status, { childList: true, characterData: true, subtree: true });
  if (progress) watch.observe(progress, { childList: true, characterData: true, subtree: true });
})();
