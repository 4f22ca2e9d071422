// The "Now running" board updates itself every data-refresh-s seconds by fetching the page and
// swapping the list in place, not by a meta refresh: a meta refresh reloads the whole page with
// no way to stop it (WCAG 2.2.1, axe's meta-refresh), and loses a screen reader's place. The
// button pauses and resumes the updates.
(() => {
  const board = document.getElementById('running-board');
  const toggle = document.getElementById('running-pause');
  if (!board || !toggle) return;
  const every = Number(board.dataset.refreshS || 5) * 1000;
  let paused = false;
  async function update() {
    if (paused) return;
    let r;
    try { r = await fetch(location.href, {cache: 'no-store', credentials: 'same-origin'}); } catch (e) { return; }
    if (!r.ok) return;
    const fresh = new DOMParser().parseFromString(await r.text(), 'text/html').getElementById('running-board');
    // Logged out meanwhile: the fetch landed on the login page; show it.
    if (!fresh) { location.reload(); return; }
    if (!paused) board.innerHTML = fresh.innerHTML;
  }
  toggle.addEventListener('click', () => {
    paused = !paused;
    toggle.textContent = paused ? 'Resume updates' : 'Pause updates';
    toggle.setAttribute('aria-pressed', String(paused));
    if (!paused) update();
  });
  setInterval(update, every);
})();
