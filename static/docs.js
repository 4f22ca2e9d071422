// The API docs page: Swagger UI from /static/swagger (vendored, so it works offline), reading
// the schema of the logged-in session.
window.addEventListener("load", () => {
  window.ui = SwaggerUIBundle({ url: "/openapi.json", dom_id: "#swagger-ui", deepLinking: true });
});
