// Sign in: the token is exchanged for an HttpOnly session cookie (POST /login), then the console loads.
"use strict";
const form = document.getElementById("login-form"), err = document.getElementById("login-error");
if (new URLSearchParams(location.search).has("failed")) err.textContent = "That token was not accepted.";
form.addEventListener("submit", async (e) => {
  e.preventDefault(); err.textContent = "";
  try {
    const r = await fetch("/login", { method: "POST", headers: { "content-type": "application/json" },
      body: JSON.stringify({ token: document.getElementById("token").value }) });
    if (r.ok) { location.replace("/"); return; }
    const body = await r.json().catch(() => ({}));
    err.textContent = body.detail || `sign-in failed (${r.status})`;
  } catch (x) { err.textContent = String(x); }
});
