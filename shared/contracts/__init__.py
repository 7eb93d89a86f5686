"""The contracts between services: what each service's skills take and return, and the vocabulary they share.

One module per service (``body``, ``perception``, ``planner``, ``brain``, ``sim``) holds its skills'
request and result models and its error codes; the service validates requests with them, and a
caller passes the result model as ``SkillClient.call(..., output=Model)``. No service imports another
service's package: what two services must agree on lives here.
"""
