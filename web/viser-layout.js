// Loaded first in viser's client page (server/routers/viser_proxy.py): keeps viser's desktop layout.
//
// The console's 3D view is a column of the page, 300–450 px wide on a laptop. viser switches to its
// mobile layout below Mantine's xs breakpoint (36em): a bottom sheet that opens expanded over the
// view (40 % of it at 1024×700) and that the server cannot collapse. Its desktop layout keeps the
// panel minimized, as the console asks (server/view3d.py); the console's own panels carry the
// controls. So the one query viser makes for that breakpoint answers "not narrow".
"use strict";
(() => {
  const matchMedia = window.matchMedia.bind(window);
  window.matchMedia = (query) =>
    /^\(max-width:\s*36em\)$/.test(String(query).trim()) ? matchMedia("not all") : matchMedia(query);
})();
