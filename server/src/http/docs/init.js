// The API's own document, from this server; no validator badge (it would send the document
// to validator.swagger.io), no other host contacted. A token for "Try it out" goes in
// "Authorize" (bearer), as for any API client.
window.addEventListener("load", () => {
  window.ui = SwaggerUIBundle({
    url: "/api/v1/openapi.json",
    dom_id: "#swagger-ui",
    validatorUrl: null,
    deepLinking: true,
    tryItOutEnabled: false,
  });
});
