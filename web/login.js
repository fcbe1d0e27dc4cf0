// The login page: exchanges a token for the console's HttpOnly, SameSite=Strict session cookie
// (POST /api/login, JSON), then goes back to ?next= (a same-site path only). /login#token=... logs in at once;
// the fragment never reaches the server and is removed from the address bar.

const $ = (id) => document.getElementById(id);

function nextPath() {
  const next = new URLSearchParams(location.search).get("next") || "/";
  // Only a path on this server: never an absolute or protocol-relative URL (open redirect).
  return next.startsWith("/") && !next.startsWith("//") && !next.startsWith("/\\") ? next : "/";
}

function status(text) {
  $("login-status").textContent = text;
}

async function login(token) {
  let res;
  try {
    res = await fetch("/api/login", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ token }),
      credentials: "same-origin",
    });
  } catch (err) {
    status(`server unreachable (${err.message})`);
    return;
  }
  const data = await res.json().catch(() => ({}));
  if (!res.ok) {
    status(data.detail || res.statusText);
    return;
  }
  status(`logged in as ${data.role}`);
  location.replace(nextPath());
}

async function showRole() {
  try {
    const who = await (await fetch("/api/whoami", { credentials: "same-origin" })).json();
    if (who.role) {
      status(`logged in as ${who.role}${who.problem ? ` (${who.problem})` : ""}`);
      $("btn-logout").classList.remove("hidden");
    } else if (who.problem) status(who.problem);
  } catch (err) {
    /* shown on submit */
  }
}

$("login-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const token = $("token").value.trim();
  $("token").value = "";
  if (token) login(token);
});
$("btn-logout").addEventListener("click", async () => {
  await fetch("/api/logout", { method: "POST", headers: { "Content-Type": "application/json" }, body: "{}" });
  $("btn-logout").classList.add("hidden");
  status("logged out");
});

const hash = new URLSearchParams(location.hash.slice(1));
if (hash.get("token")) {
  const token = hash.get("token");
  history.replaceState(null, "", location.pathname + location.search);
  login(token);
} else showRole();
