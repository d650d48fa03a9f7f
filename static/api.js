// The REST client of the dashboard: the API key (this tab's session storage only), JSON in
// and out, and errors that keep the server's field-by-field messages.

const KEY_STORAGE = "locus.key";
let apiKey = sessionStorage.getItem(KEY_STORAGE);

export const enc = encodeURIComponent;

export function getKey() { return apiKey; }

export function setKey(value) {
  apiKey = value || null;
  if (apiKey) sessionStorage.setItem(KEY_STORAGE, apiKey);
  else sessionStorage.removeItem(KEY_STORAGE);
}

export function authHeaders() {
  return apiKey ? { Authorization: `Bearer ${apiKey}` } : {};
}

/** An answer other than 2xx: `status`, the server's `detail`, its `errors` ([{field, message}])
 * and, for 412, the site's current version (`etag`). */
export class ApiError extends Error {
  constructor(status, statusText, url, body, etag) {
    const detail = body?.detail ?? "";
    super(detail ? String(detail) : `${status} ${statusText} for ${url}`);
    this.status = status;
    this.detail = detail;
    this.errors = Array.isArray(body?.errors) ? body.errors : [];
    this.etag = etag;
  }
}

/** fetch() with the key; throws ApiError unless the answer is 2xx. */
export async function apiFetch(url, { method = "GET", json, body, headers = {}, ifMatch } = {}) {
  const h = { Accept: "application/json", ...authHeaders(), ...headers };
  if (json !== undefined) { h["Content-Type"] = "application/json"; body = JSON.stringify(json); }
  if (ifMatch) h["If-Match"] = ifMatch;
  const response = await fetch(url, { method, headers: h, body, cache: "no-store" });
  if (!response.ok) {
    let parsed = null;
    try { parsed = await response.json(); } catch { /* not JSON */ }
    throw new ApiError(response.status, response.statusText, url, parsed, response.headers.get("ETag"));
  }
  return response;
}

export async function getJSON(url) {
  return (await apiFetch(url)).json();
}

/** An image the server guards with the key: fetched with it, shown from a blob URL. */
export async function imageObjectUrl(url) {
  return URL.createObjectURL(await (await apiFetch(url)).blob());
}
