"""A job's inputs: scan files checked, loaded, posed, cleaned and put in the canonical frame; HDRIs; the inventory of a job's folders; what each input costs in memory."""
